# syntax=docker/dockerfile:1
# The `joyra` image the Helm chart runs (helm/joyra, docs/cluster.md):
#   docker build -t REGISTRY/joyra:0.1.0 .
# Stage 1 builds the one binary in the Rust image (the release profile, the lock file as it
# is); stage 2 is a slim Debian of the same release (the same glibc) with the binary, a shell
# for the chart's small scripts, and a non-root user whose ids the chart's securityContext
# names (10001). Nothing is written at run time outside the volumes the chart mounts: /tmp,
# /data, /var/lib/joyra and /dev/shm.

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p joyra-coordinator --bin joyra \
    && install -D -m 0755 target/release/joyra /out/joyra

FROM debian:bookworm-slim
RUN groupadd --system --gid 10001 joyra \
    && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /tmp \
       --shell /usr/sbin/nologin joyra
COPY --from=build /out/joyra /usr/local/bin/joyra
ENV HOME=/tmp NO_COLOR=1
WORKDIR /tmp
USER 10001:10001
ENTRYPOINT ["joyra"]
CMD ["--help"]
