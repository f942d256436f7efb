# One node on its embedded sled store:
#   docker compose -f docker/compose.yaml up
# Two nodes on one PostgreSQL place store (the "cluster" profile):
#   docker compose -f docker/compose.yaml --profile cluster up postgres node-a node-b
# Weights: the shipped model (compiled into the binary, models/README.md) unless
# OVERLAPD_WEIGHTS names a mounted checkpoint (/weights/model.pth.tar), random:SEED (untrained,
# for a dry run) or none (descriptor endpoints only).
# OVERLAPD_PRECISION=bf16 computes the network's products in bf16 (faster on a CPU with AVX512-BF16, emulated elsewhere).
#
# Ports are published on 127.0.0.1 only: overlapd has no authentication or TLS yet, so it is not
# exposed beyond this machine by default. To serve other machines, put it behind a reverse proxy
# that terminates TLS and authenticates (and publish the proxy), or change "127.0.0.1:8080:8080"
# to "8080:8080" on a network you trust.

x-node: &node
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: overlapd:latest
  stop_signal: SIGTERM
  stop_grace_period: 30s
  restart: unless-stopped

services:
  overlapd:
    <<: *node
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:8080:8080"
    environment:
      OVERLAPD_WEIGHTS: ${OVERLAPD_WEIGHTS:-}
      OVERLAPD_SENSOR: ${OVERLAPD_SENSOR:-kitti64}
      OVERLAPD_PRECISION: ${OVERLAPD_PRECISION:-f32}
      OVERLAPD_LOG: ${OVERLAPD_LOG:-info}
    volumes:
      - overlapd-data:/var/lib/overlapd/data
      # - ./weights:/weights:ro

  # --- the "cluster" profile: PostgreSQL and two overlapd nodes that share it ---
  postgres:
    profiles: [cluster]
    image: postgres:15
    environment:
      POSTGRES_USER: overlapd
      POSTGRES_PASSWORD: ${OVERLAPD_PG_PASSWORD:-overlapd}
      POSTGRES_DB: overlapd
    volumes:
      - overlapd-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U overlapd -d overlapd"]
      interval: 2s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  node-a: &cluster-node
    <<: *node
    profiles: [cluster]
    depends_on:
      postgres:
        condition: service_healthy
    ports:
      - "127.0.0.1:50061:50051"
      - "127.0.0.1:8081:8080"
    environment: &cluster-env
      OVERLAPD_STORE: postgres://overlapd:${OVERLAPD_PG_PASSWORD:-overlapd}@postgres:5432/overlapd
      OVERLAPD_WEIGHTS: ${OVERLAPD_WEIGHTS:-}
      OVERLAPD_SENSOR: ${OVERLAPD_SENSOR:-kitti64}
      OVERLAPD_PRECISION: ${OVERLAPD_PRECISION:-f32}
      OVERLAPD_LOG: ${OVERLAPD_LOG:-info}

  node-b:
    <<: *cluster-node
    ports:
      - "127.0.0.1:50062:50051"
      - "127.0.0.1:8082:8080"

volumes:
  overlapd-data:
  overlapd-pg:
