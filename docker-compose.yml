# The fleet on Docker Compose: one coordinator, any number of workers, GPU trainers.
#
#   ./deploy/make-token                        # once: the shared token (deploy/token, gitignored)
#   docker compose up -d --scale worker=40     # coordinator and 40 workers on this host
#   docker compose --profile gpu up -d         # ... and a GPU trainer
#   open http://localhost:8080/                # dashboard; /metrics for Prometheus
#   docker compose stop worker                 # SIGTERM: workers hand their leases back
#
# On other hosts (same checkout, same deploy/token), join a coordinator elsewhere:
#   COORDINATOR_URL=http://HOST:50051 docker compose up -d --no-deps --scale worker=8 worker
#   COORDINATOR_URL=http://HOST:50051 docker compose up -d --no-deps trainer     # GPU host
#
# tests/tests/compose.rs checks this file against the Dockerfile and the binaries' --help.

name: quadcopter-imitation

x-cpu-image: &cpu-image
  context: .
  dockerfile: Dockerfile
  target: runtime

services:
  coordinator:
    image: quadcopter-imitation:latest
    build: *cpu-image
    # Listens on every interface (it has a token): 8080 (REST, dashboard, /metrics), 50051 (gRPC).
    command: ["coordinator", "serve", "--data-dir", "/data"]
    environment:
      COORDINATOR_TOKEN_FILE: /run/secrets/token
      COORDINATOR_HTTP_ADDR: 0.0.0.0:8080
      COORDINATOR_GRPC_ADDR: 0.0.0.0:50051
    secrets:
      - token
    volumes:
      - coordinator-data:/data
    ports:
      - "8080:8080"
      - "50051:50051"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/metrics"]
      interval: 10s
      timeout: 3s
      retries: 5
      start_period: 10s
    stop_grace_period: 30s
    restart: unless-stopped

  # Scale with --scale worker=N. Each worker solves on all the cores its container may use
  # (no --threads: it defaults to the available parallelism, cgroup CPU limits included) and
  # reports its container's host name, so N workers show up as N rows on the dashboard.
  worker:
    image: quadcopter-imitation:latest
    build: *cpu-image
    command:
      - worker
      - --coordinator
      - ${COORDINATOR_URL:-http://coordinator:50051}
      - --token-file
      - /run/secrets/token
    secrets:
      - token
    depends_on:
      coordinator:
        condition: service_healthy
    # SIGTERM, then this long for the worker to submit finished jobs and release the rest.
    stop_grace_period: 30s
    restart: unless-stopped

  # A GPU trainer: burn's wgpu backend over Vulkan, on one NVIDIA GPU of its host (NVIDIA driver
  # and NVIDIA Container Toolkit installed). In the `gpu` profile, so a plain `up` on a host
  # without a GPU leaves it out; naming the service (`up trainer`) enables it.
  trainer:
    profiles: [gpu]
    image: quadcopter-imitation:gpu
    build:
      context: .
      dockerfile: Dockerfile
      target: gpu
      args:
        TRAINER_FEATURES: wgpu
    command:
      - trainer
      - --coordinator
      - ${COORDINATOR_URL:-http://coordinator:50051}
      - --backend
      - wgpu
      - --token-file
      - /run/secrets/token
      - --cache-dir
      - /cache
    environment:
      # Vulkan needs the driver's graphics libraries in the container, not only CUDA's.
      NVIDIA_DRIVER_CAPABILITIES: compute,utility,graphics
    secrets:
      - token
    volumes:
      # Fetched shards, kept per container across restarts (trainers never share a cache).
      - /cache
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    depends_on:
      coordinator:
        condition: service_healthy
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  # The coordinator's SQLite database and sealed Parquet shards.
  coordinator-data:

secrets:
  # The fleet's shared bearer token; create it with ./deploy/make-token.
  token:
    file: ./deploy/token
