# The fixlab lab: a Zenoh router and one container per service.
#   docker compose up          on a host with a Docker engine
#   fixlab up                  everywhere else: the same services, run as local processes
# `fixlab up` runs each service's `command` with its `environment`; hosts of other services
# in endpoints and 0.0.0.0 become 127.0.0.1, and a named volume becomes a folder under
# $FIXLAB_HOME. `x-fixlab-local` gives the local command that stands for an image's own
# entrypoint (the router: fixlab's router-mode session instead of zenohd).
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    x-fixlab-local: ["fixlab", "service", "router"]
    ports:
      - "7447:7447"
    environment:
      RUST_LOG: "warn"
    restart: unless-stopped

  analysis:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "analysis", "--connect", "tcp/router:7447"]
    environment:
      RUST_LOG: "warn"
    volumes:
      - sessions:/data/sessions
    depends_on:
      - router
    restart: unless-stopped

  world:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "world", "--connect", "tcp/router:7447"]
    environment:
      RUST_LOG: "warn"
    depends_on:
      - router
    restart: unless-stopped

  target-robot:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "target-robot", "--connect", "tcp/router:7447"]
    environment:
      RUST_LOG: "warn"
    depends_on:
      - router
    restart: unless-stopped

  vision:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "vision", "--connect", "tcp/router:7447"]
    environment:
      RUST_LOG: "warn"
    depends_on:
      - router
    restart: unless-stopped

  head-controller:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "head-controller", "--connect", "tcp/router:7447"]
    environment:
      RUST_LOG: "warn"
    depends_on:
      - router
    restart: unless-stopped

  recorder:
    build: .
    image: fixlab:latest
    command: ["fixlab", "service", "recorder", "--connect", "tcp/router:7447"]
    environment:
      RUST_LOG: "warn"
      FIXLAB_SESSIONS_DIR: "/data/sessions"
    volumes:
      - sessions:/data/sessions
    depends_on:
      - router
    restart: unless-stopped

volumes:
  sessions: {}
