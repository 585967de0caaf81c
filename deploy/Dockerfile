# Container image of srtf. Build from the repository root:
#   docker build -f deploy/Dockerfile -t srtf .
#   docker run -p 8080:8080 -v srtf-data:/data srtf
# The runtime image carries Mesa's software Vulkan driver (lavapipe), so it
# renders without a GPU; with the NVIDIA container toolkit a hardware
# adapter is preferred automatically.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin srtf && cp target/release/srtf /usr/local/bin/srtf

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends mesa-vulkan-drivers libvulkan1 ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /usr/local/bin/srtf /usr/local/bin/srtf
RUN useradd --system --create-home --home-dir /data srtf
USER srtf
VOLUME /data
EXPOSE 8080
ENV SRTF_LOG_FORMAT=json RUST_LOG=info
# srtf checkpoints running jobs on SIGTERM; give it time (docker stop -t 90).
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/srtf", "serve"]
CMD ["--addr", "0.0.0.0:8080", "--data", "/data"]
