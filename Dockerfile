# Builds and runs `warden serve` with its data on a volume.
#   docker build -t warden .
#   docker run -p 8080:8080 -p 50051:50051 -v warden-data:/data warden
# The first start prints an admin token and writes it to /data/admin.token.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY migrations migrations
COPY config config
COPY assets assets
COPY src src
RUN cargo build --release --locked && cp target/release/warden /usr/local/bin/warden

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /data warden \
    && mkdir -p /data && chown warden /data
COPY --from=build /usr/local/bin/warden /usr/local/bin/warden
USER warden
VOLUME /data
ENV WARDEN__STORAGE__DATA_DIR=/data \
    WARDEN__SERVER__REST_ADDR=0.0.0.0:8080 \
    WARDEN__SERVER__GRPC_ADDR=0.0.0.0:50051 \
    WARDEN__LOG__FORMAT=json
EXPOSE 8080 50051
ENTRYPOINT ["/usr/local/bin/warden"]
CMD ["serve"]
