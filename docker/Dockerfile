# overlapd: multi-stage build, non-root runtime, the store on a volume.
# Build from the repository root:  docker build -f docker/Dockerfile -t overlapd .
# It mirrors .ci/run: the same cargo release build; protoc comes from the protoc-bin-vendored crate.

FROM rust:1-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY src src
COPY benches benches
COPY migrations migrations
RUN cargo build --release --locked --bin overlapd \
 && install -D target/release/overlapd /out/overlapd

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /var/lib/overlapd --create-home overlapd
COPY --from=build /out/overlapd /usr/local/bin/overlapd
USER overlapd
WORKDIR /var/lib/overlapd
ENV OVERLAPD_DATA_DIR=/var/lib/overlapd/data \
    OVERLAPD_GRPC_LISTEN=0.0.0.0:50051 \
    OVERLAPD_HTTP_LISTEN=0.0.0.0:8080
VOLUME ["/var/lib/overlapd/data"]
EXPOSE 50051 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
ENTRYPOINT ["overlapd"]
CMD ["serve"]
