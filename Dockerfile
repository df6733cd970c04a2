# syntax=docker/dockerfile:1
#
# One image for the whole fleet: the `coordinator`, `worker` and `trainer` release binaries on
# debian:bookworm-slim. docker-compose.yml builds two targets from it:
#   runtime (the default, last stage)      coordinator, workers, CPU trainers
#   gpu     with --build-arg TRAINER_FEATURES=wgpu
#                                          the trainer built with burn's wgpu backend, plus the
#                                          Vulkan loader; run it with an NVIDIA GPU reservation
# By hand:
#   docker build -t quadcopter-imitation .
#   docker build --target gpu --build-arg TRAINER_FEATURES=wgpu -t quadcopter-imitation:gpu .
#
# Dependencies are compiled in their own layer (cargo-chef), so editing the project's sources
# rebuilds only the workspace crates, not the ~900 crates under them.

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

FROM rust:${RUST_VERSION}-slim-${DEBIAN_RELEASE} AS chef
ARG CARGO_CHEF_VERSION=0.1.78
RUN cargo install --locked cargo-chef --version ${CARGO_CHEF_VERSION}
WORKDIR /src

# The recipe holds only the manifests and Cargo.lock: it changes when dependencies do.
FROM chef AS planner
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

FROM chef AS builder
# Empty for the CPU image; `wgpu` compiles the trainer with `--features trainer/wgpu`.
ARG TRAINER_FEATURES=""
COPY --from=planner /src/recipe.json recipe.json
# The cached dependency layer: every dependency of the workspace, with the same features as
# the build below, against dummy sources.
RUN cargo chef cook --release --recipe-path recipe.json \
        ${TRAINER_FEATURES:+--features trainer/${TRAINER_FEATURES}}
COPY . .
# The release profile keeps line tables for backtraces (133 of the coordinator's 157 MB); the
# images carry symbols only.
RUN cargo build --release --locked --bins \
        ${TRAINER_FEATURES:+--features trainer/${TRAINER_FEATURES}} \
    && mkdir -p /out \
    && cp target/release/coordinator target/release/worker target/release/trainer /out/ \
    && strip --strip-debug /out/coordinator /out/worker /out/trainer

# What every runtime image shares: curl for the coordinator's health check (GET /metrics), CA
# certificates, and an unprivileged user whose directories seed the compose volumes.
FROM debian:${DEBIAN_RELEASE}-slim AS base
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 --user-group --home-dir /home/fleet --create-home fleet \
    && mkdir -p /data /cache \
    && chown fleet:fleet /data /cache
WORKDIR /home/fleet
ENV RUST_LOG=info

# GPU trainers: the Vulkan loader (the NVIDIA container toolkit mounts the driver's ICD when the
# `graphics` capability is asked for), and the trainer built with TRAINER_FEATURES=wgpu.
FROM base AS gpu
RUN apt-get update \
    && apt-get install -y --no-install-recommends libvulkan1 \
    && rm -rf /var/lib/apt/lists/*
ENV NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
COPY --from=builder /out/coordinator /out/worker /out/trainer /usr/local/bin/
USER fleet
CMD ["trainer", "--help"]

# The default image: coordinator, workers and CPU trainers.
FROM base AS runtime
COPY --from=builder /out/coordinator /out/worker /out/trainer /usr/local/bin/
USER fleet
EXPOSE 8080 50051
CMD ["coordinator", "serve", "--data-dir", "/data"]
