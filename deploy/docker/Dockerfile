# syntax=docker/dockerfile:1
# The service image: built with cargo-chef (dependencies cached in their own layer), run
# on distroless as a non-root user. The last stage (the default) is the service; the
# `agent` stage is the robot-side agent (deploy/compose.yaml's simulated robots).
#
#   docker build -f deploy/docker/Dockerfile -t stereonav .
#   docker build -f deploy/docker/Dockerfile --target agent -t stereonav-agent .
#   docker run --rm -p 50051:50051 -p 8080:8080 -v "$PWD/etc:/etc/stereonav:ro" stereonav
#
# The command below listens on every address, so it needs tokens and TLS mounted under
# /etc/stereonav (see deploy/systemd/stereonav.service for what goes there), and a volume
# writable by the image's user (uid 65532) at /var/lib/stereonav for the robots' state:
#   docker run ... -v stereonav-state:/var/lib/stereonav stereonav
# Not built here (no Docker on the development machine): the builder stage runs the same
# `cargo build --release` as CI's release check.

FROM rust:1.95-bookworm AS chef
RUN cargo install cargo-chef --locked --version 0.1.78
WORKDIR /src

FROM chef AS planner
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

FROM chef AS builder
COPY --from=planner /src/recipe.json recipe.json
RUN cargo chef cook --release --recipe-path recipe.json -p stereonav-server -p stereonav-agent
COPY . .
# The same build as on a developer's machine (.cargo/config.toml: x86-64-v2).
RUN cargo build --release --locked -p stereonav-server --bin stereonav -p stereonav-agent --bin stereonav-agent

FROM gcr.io/distroless/cc-debian12:nonroot AS agent
COPY --from=builder /src/target/release/stereonav-agent /usr/local/bin/stereonav-agent
USER nonroot:nonroot
ENTRYPOINT ["/usr/local/bin/stereonav-agent"]

FROM gcr.io/distroless/cc-debian12:nonroot AS runtime
COPY --from=builder /src/target/release/stereonav /usr/local/bin/stereonav
USER nonroot:nonroot
# gRPC, REST (/healthz, /readyz, /metrics), Zenoh, plaintext gRPC health (probes).
EXPOSE 50051 8080 7447 50052
ENTRYPOINT ["/usr/local/bin/stereonav"]
CMD ["serve", "--grpc-addr", "0.0.0.0:50051", "--http-addr", "0.0.0.0:8080", "--tokens", "/etc/stereonav/tokens.toml", "--tls-cert", "/etc/stereonav/certs/server.pem", "--tls-key", "/etc/stereonav/certs/server.key", "--client-ca", "/etc/stereonav/certs/ca.pem", "--zenoh-endpoint", "tls/0.0.0.0:7447", "--zenoh-acl", "/etc/stereonav/certs/zenoh-acl.json5", "--state-dir", "/var/lib/stereonav", "--grpc-health-addr", "0.0.0.0:50052"]
