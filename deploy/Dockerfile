# Two static-ish binaries in one small image: `glimpse` (coordinator + CLI) and `glimpse-worker`.
# Build from the repository root:  docker build -f deploy/Dockerfile -t glimpse:latest .
# Both bases are build arguments, for registries that mirror them under other names. Without
# any registry, `deploy/ci-image.sh` makes an image from built binaries instead.
ARG BUILD_IMAGE=rust:1.95-bookworm
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BUILD_IMAGE} AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin glimpse --bin glimpse-worker

FROM ${BASE_IMAGE}
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /nonexistent glimpse \
    && mkdir -p /cache /state && chown glimpse /cache /state
COPY --from=build /src/target/release/glimpse /usr/local/bin/glimpse
COPY --from=build /src/target/release/glimpse-worker /usr/local/bin/glimpse-worker
USER glimpse
# gRPC (jobs + workers + health + reflection) and Prometheus metrics.
EXPOSE 50051 9100
ENTRYPOINT ["/usr/local/bin/glimpse"]
CMD ["serve", "--listen", "0.0.0.0:50051", "--state", "/state/glimpse.db", "--cache", "/cache", "--metrics", "0.0.0.0:9100"]
