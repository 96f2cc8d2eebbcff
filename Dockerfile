# One image for every fixlab service; compose.yaml picks the service with its command.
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
VOLUME ["/data/sessions"]
CMD ["fixlab", "--help"]
