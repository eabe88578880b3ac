# A fleet on one machine: a Zenoh router with a memory storage for the robots' states,
# three service replicas, and two simulated robots (one over gRPC with two replica URLs,
# one over Zenoh).
#
#   docker compose -f deploy/compose.yaml up --build
#   curl http://127.0.0.1:8080/v1/robots      # every robot with its owner
#   curl http://127.0.0.1:8080/v1/replicas    # the membership with each replica's load
#
# The replicas talk on the compose network without authentication
# (--allow-unauthenticated): only REST of replica-1 is published, on loopback. For a
# shared network use tokens and TLS as deploy/systemd/stereonav.service does.
# Not run here (no Docker on the development machine); tests/deploy.rs checks its flags
# against the binaries.

x-replica: &replica
  build:
    context: ..
    dockerfile: deploy/docker/Dockerfile
  image: stereonav:dev
  depends_on: [router]
  volumes:
    - ./compose-serve.toml:/etc/stereonav/serve.toml:ro
  restart: unless-stopped

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    restart: unless-stopped

  replica-1:
    <<: *replica
    command: ["serve", "--replica-id", "replica-1", "--zenoh-mode", "client", "--zenoh-connect", "tcp/router:7447", "--grpc-addr", "0.0.0.0:50051", "--http-addr", "0.0.0.0:8080", "--config", "/etc/stereonav/serve.toml", "--allow-unauthenticated"]
    ports:
      - "127.0.0.1:8080:8080"

  replica-2:
    <<: *replica
    command: ["serve", "--replica-id", "replica-2", "--zenoh-mode", "client", "--zenoh-connect", "tcp/router:7447", "--grpc-addr", "0.0.0.0:50051", "--http-addr", "0.0.0.0:8080", "--config", "/etc/stereonav/serve.toml", "--allow-unauthenticated"]

  replica-3:
    <<: *replica
    command: ["serve", "--replica-id", "replica-3", "--zenoh-mode", "client", "--zenoh-connect", "tcp/router:7447", "--grpc-addr", "0.0.0.0:50051", "--http-addr", "0.0.0.0:8080", "--config", "/etc/stereonav/serve.toml", "--allow-unauthenticated"]

  robot-grpc:
    build:
      context: ..
      dockerfile: deploy/docker/Dockerfile
      target: agent
    image: stereonav-agent:dev
    depends_on: [replica-1, replica-2]
    command: ["--server", "http://replica-1:50051,http://replica-2:50051", "--robot-id", "sim-grpc", "--sim-scene", "/scenes/corridor-box.toml", "--goal", "3,0"]
    volumes:
      - ../scenes:/scenes:ro
    restart: on-failure

  robot-zenoh:
    image: stereonav-agent:dev
    depends_on: [router, robot-grpc]
    command: ["--zenoh", "tcp/router:7447", "--robot-id", "sim-zenoh", "--sim-scene", "/scenes/open-floor.toml", "--goal", "3,0"]
    volumes:
      - ../scenes:/scenes:ro
    restart: on-failure
