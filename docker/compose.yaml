# docker compose -f docker/compose.yaml up
# Weights: mount a checkpoint and set OVERLAPD_WEIGHTS=/weights/model.pth.tar, or use random:SEED
# for a dry run (untrained). Without weights only the descriptor endpoints work.
services:
  overlapd:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: overlapd:latest
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:8080:8080"
    environment:
      OVERLAPD_WEIGHTS: ${OVERLAPD_WEIGHTS:-}
      OVERLAPD_SENSOR: ${OVERLAPD_SENSOR:-kitti64}
      OVERLAPD_LOG: ${OVERLAPD_LOG:-info}
    volumes:
      - overlapd-data:/var/lib/overlapd/data
      # - ./weights:/weights:ro
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  overlapd-data:
