# One image for every fixlab service (the router too); compose.yaml picks it with its command.
FROM python:3.11-slim
WORKDIR /opt/fixlab
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY sim sim
COPY analysis analysis
COPY services services
COPY scripts scripts
# sapien pulls in the GUI build of OpenCV; put the headless build back (FIELD-NOTES).
RUN pip install --no-cache-dir . \
 && pip uninstall -y opencv-python \
 && pip install --no-cache-dir --force-reinstall --no-deps opencv-python-headless
# The services run as an unprivileged user that owns only its home and the sessions folder
# (a new named volume takes this folder's owner). Its uid is the one `fixlab certs --uid`
# gives the services' keys to, so the secrets mounted in /run/secrets are readable.
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/fixlab --create-home \
        --shell /usr/sbin/nologin fixlab \
 && mkdir -p /data/sessions \
 && chown fixlab:fixlab /data/sessions
ENV FIXLAB_HOME=/var/lib/fixlab
USER 10001:10001
VOLUME ["/data/sessions"]
CMD ["fixlab", "--help"]
