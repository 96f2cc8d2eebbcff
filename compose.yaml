# The fixlab lab: a Zenoh router and one container per service, every link mutual TLS.
#   fixlab certs --out ./certs --uid 10001   the lab CA and one certificate per service
#   docker compose up                        on a host with a Docker engine
#   fixlab up [--secure]                     everywhere else: the same services, as local processes
# The router (fixlab's own router-mode session, so the access rules are built from the key
# table: services/security.py) listens on tls/ only, asks every client for a certificate
# signed by the lab CA and lets each service publish only its own keys. Each container gets
# only its own key, as a secret in /run/secrets; containers run as the user fixlab (10001).
# `fixlab up` runs each service's `command` with its `environment`; hosts of other services in
# endpoints and 0.0.0.0 become 127.0.0.1, and a named volume becomes a folder under
# $FIXLAB_HOME. `fixlab up --secure` keeps TLS (/run/secrets is $FIXLAB_HOME/certs); plain
# `fixlab up` drops `--tls-dir` and dials tcp/ on loopback.
services:
  router:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "router", "--listen", "tls/0.0.0.0:7447",
              "--no-multicast-scouting", "--tls-dir", "/run/secrets"]
    ports:
      - "127.0.0.1:7447:7447"  # TLS only, and only on the host's loopback
    environment:
      RUST_LOG: "warn"
    secrets:
      - {source: ca, target: ca.crt}
      - {source: router-crt, target: router.crt}
      - {source: router-key, target: router.key}
    restart: unless-stopped

  analysis:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "analysis", "--connect", "tls/router:7447",
              "--tls-dir", "/run/secrets"]
    environment:
      RUST_LOG: "warn"
    volumes:
      - sessions:/data/sessions
    secrets:
      - {source: ca, target: ca.crt}
      - {source: analysis-crt, target: analysis.crt}
      - {source: analysis-key, target: analysis.key}
    depends_on:
      - router
    restart: unless-stopped

  world:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "world", "--connect", "tls/router:7447",
              "--tls-dir", "/run/secrets"]
    environment:
      RUST_LOG: "warn"
    secrets:
      - {source: ca, target: ca.crt}
      - {source: world-crt, target: world.crt}
      - {source: world-key, target: world.key}
    depends_on:
      - router
    restart: unless-stopped

  target-robot:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "target-robot", "--connect", "tls/router:7447",
              "--tls-dir", "/run/secrets"]
    environment:
      RUST_LOG: "warn"
    secrets:
      - {source: ca, target: ca.crt}
      - {source: target-robot-crt, target: target-robot.crt}
      - {source: target-robot-key, target: target-robot.key}
    depends_on:
      - router
    restart: unless-stopped

  zoom-controller:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "zoom-controller", "--connect", "tls/router:7447",
              "--tls-dir", "/run/secrets"]
    environment:
      RUST_LOG: "warn"
    secrets:
      - {source: ca, target: ca.crt}
      - {source: zoom-controller-crt, target: zoom-controller.crt}
      - {source: zoom-controller-key, target: zoom-controller.key}
    depends_on:
      - router
    restart: unless-stopped

  vision:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "vision", "--connect", "tls/router:7447",
              "--tls-dir", "/run/secrets"]
    environment:
      RUST_LOG: "warn"
    secrets:
      - {source: ca, target: ca.crt}
      - {source: vision-crt, target: vision.crt}
      - {source: vision-key, target: vision.key}
    depends_on:
      - router
    restart: unless-stopped

  head-controller:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "head-controller", "--connect", "tls/router:7447",
              "--tls-dir", "/run/secrets"]
    environment:
      RUST_LOG: "warn"
    secrets:
      - {source: ca, target: ca.crt}
      - {source: head-controller-crt, target: head-controller.crt}
      - {source: head-controller-key, target: head-controller.key}
    depends_on:
      - router
    restart: unless-stopped

  recorder:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "recorder", "--connect", "tls/router:7447",
              "--tls-dir", "/run/secrets"]
    environment:
      RUST_LOG: "warn"
      FIXLAB_SESSIONS_DIR: "/data/sessions"
    volumes:
      - sessions:/data/sessions
    secrets:
      - {source: ca, target: ca.crt}
      - {source: recorder-crt, target: recorder.crt}
      - {source: recorder-key, target: recorder.key}
    depends_on:
      - router
    restart: unless-stopped

  # Sweeps on a cluster (README): `docker compose --profile cluster up dask-scheduler
  # dask-worker-1 dask-worker-2`, then `fixlab campaign all --virtual --cluster
  # tcp://127.0.0.1:8786` (or `fixlab validate ... --cluster ...`). The workers run virtual
  # labs only and never join the lab's router; `docker compose up` without the profile starts
  # none of this, nor does `fixlab up`. One thread per worker: a virtual run keeps one core
  # busy. A task whose worker dies is run once more, then reported lost (as --jobs does).
  dask-scheduler:
    build: .
    image: fixlab:latest
    profiles: [cluster]
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    ports:
      # Plain TCP, unauthenticated: on the host's loopback only. Workers on other machines
      # need it on an address they reach: the host's private-network one (README).
      - "127.0.0.1:8786:8786"
    environment:
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "1"
    restart: unless-stopped

  dask-worker-1:
    build: .
    image: fixlab:latest
    profiles: [cluster]
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1",
              "--no-dashboard", "--local-directory", "/tmp/dask"]
    depends_on:
      - dask-scheduler
    restart: unless-stopped

  dask-worker-2:
    build: .
    image: fixlab:latest
    profiles: [cluster]
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1",
              "--no-dashboard", "--local-directory", "/tmp/dask"]
    depends_on:
      - dask-scheduler
    restart: unless-stopped

volumes:
  # The sessions on the host, in ./sessions beside this file (a bind mount: `mkdir -p sessions
  # && sudo chown 10001 sessions` first), so that host-side tools open them with
  # FIXLAB_SESSIONS_DIR=$PWD/sessions (README, "Sessions wherever the lab runs"). `fixlab up`
  # keeps them in $FIXLAB_HOME/sessions instead.
  sessions:
    driver: local
    driver_opts: {type: none, o: bind, device: "${PWD}/sessions"}

# Made by `fixlab certs --out ./certs` (keys mode 0600; `--uid 10001` gives the services' keys
# to the containers' user).
secrets:
  ca: {file: ./certs/ca.crt}
  router-crt: {file: ./certs/router.crt}
  router-key: {file: ./certs/router.key}
  analysis-crt: {file: ./certs/analysis.crt}
  analysis-key: {file: ./certs/analysis.key}
  world-crt: {file: ./certs/world.crt}
  world-key: {file: ./certs/world.key}
  zoom-controller-crt: {file: ./certs/zoom-controller.crt}
  zoom-controller-key: {file: ./certs/zoom-controller.key}
  target-robot-crt: {file: ./certs/target-robot.crt}
  target-robot-key: {file: ./certs/target-robot.key}
  vision-crt: {file: ./certs/vision.crt}
  vision-key: {file: ./certs/vision.key}
  head-controller-crt: {file: ./certs/head-controller.crt}
  head-controller-key: {file: ./certs/head-controller.key}
  recorder-crt: {file: ./certs/recorder.crt}
  recorder-key: {file: ./certs/recorder.key}
