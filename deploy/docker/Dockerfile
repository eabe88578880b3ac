# syntax=docker/dockerfile:1
# The service image: built with cargo-chef (dependencies cached in their own layer), run
# on distroless as a non-root user.
#
#   docker build -f deploy/docker/Dockerfile -t stereonav .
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
RUN cargo chef cook --release --recipe-path recipe.json -p stereonav-server
COPY . .
# The same build as on a developer's machine (.cargo/config.toml: x86-64-v2).
RUN cargo build --release --locked -p stereonav-server --bin stereonav

FROM gcr.io/distroless/cc-debian12:nonroot AS runtime
COPY --from=builder /src/target/release/stereonav /usr/local/bin/stereonav
USER nonroot:nonroot
# gRPC, REST (/healthz, /readyz, /metrics), Zenoh.
EXPOSE 50051 8080 7447
ENTRYPOINT ["/usr/local/bin/stereonav"]
CMD ["serve", "--grpc-addr", "0.0.0.0:50051", "--http-addr", "0.0.0.0:8080", "--tokens", "/etc/stereonav/tokens.toml", "--tls-cert", "/etc/stereonav/certs/server.pem", "--tls-key", "/etc/stereonav/certs/server.key", "--client-ca", "/etc/stereonav/certs/ca.pem", "--zenoh-endpoint", "tls/0.0.0.0:7447", "--zenoh-acl", "/etc/stereonav/certs/zenoh-acl.json5", "--state-dir", "/var/lib/stereonav"]
