# overlapd: multi-stage build, non-root runtime, the store on a volume.
# Build from the repository root:  docker build -f docker/Dockerfile -t overlapd .
# It mirrors .ci/run: the same cargo release build; protoc comes from the protoc-bin-vendored crate.

FROM rust:1-bookworm AS build
WORKDIR /src
# dependencies first, in their own layer: a source change does not rebuild them
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY migrations migrations
RUN mkdir -p src benches \
 && echo 'fn main() {}' > src/main.rs && echo '' > src/lib.rs \
 && for b in inference service page; do echo 'fn main() {}' > benches/$b.rs; done \
 && cargo build --release --locked --bin overlapd \
 && rm -rf src benches target/release/.fingerprint/overlapd-*
COPY src src
COPY benches benches
# the shipped model, compiled into the binary (src/model/shipped.rs)
COPY models models
RUN cargo build --release --locked --bin overlapd \
 && install -D target/release/overlapd /out/overlapd \
 && strip /out/overlapd

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /var/lib/overlapd --create-home overlapd \
 && install -d -o overlapd -g overlapd -m 0750 /var/lib/overlapd/data
COPY --from=build /out/overlapd /usr/local/bin/overlapd
USER overlapd
WORKDIR /var/lib/overlapd
ENV OVERLAPD_DATA_DIR=/var/lib/overlapd/data \
    OVERLAPD_GRPC_LISTEN=0.0.0.0:50051 \
    OVERLAPD_HTTP_LISTEN=0.0.0.0:8080
# the directory exists and belongs to uid 10001 before it becomes a volume, so a new named
# volume starts out writable by the service
VOLUME ["/var/lib/overlapd/data"]
EXPOSE 50051 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
ENTRYPOINT ["overlapd"]
CMD ["serve"]
