# dashpose service image: multi-stage, runs as a non-root user, with a HEALTHCHECK.
# Not built or run in this project's CI (no container runtime there); kept deliberately simple.
#   docker build -f docker/Dockerfile -t dashpose .
#   docker run -p 8080:8080 -v dashpose-data:/data dashpose

FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin dashpose

FROM debian:bookworm-slim
# ffmpeg decodes uploaded videos; curl serves the HEALTHCHECK.
RUN apt-get update \
 && apt-get install -y --no-install-recommends ffmpeg curl ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /data dashpose \
 && mkdir -p /data && chown dashpose /data
COPY --from=build /src/target/release/dashpose /usr/local/bin/dashpose
USER dashpose
ENV DASHPOSE_DATA_DIR=/data DASHPOSE_LISTEN=0.0.0.0:8080 RUST_LOG=info
VOLUME /data
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/readyz || exit 1
ENTRYPOINT ["dashpose"]
CMD ["serve"]
