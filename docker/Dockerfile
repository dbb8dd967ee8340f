# alc-server in a container.
#
#   docker build -f docker/Dockerfile -t alc-server .        (from the repository root)
#   docker run --rm -p 50051:50051 alc-server
#
# Stage 1 builds a statically linked binary (glibc, crt-static) in the
# official Rust image; stage 2 is a distroless static image with nothing but
# the binary, CA certificates and a non-root user. The health check speaks
# the gRPC health protocol through the binary itself (`alc-server
# --health-check`), so the image needs no grpc_health_probe.

FROM rust:1.95-bookworm AS build
WORKDIR /src
# The whole workspace: cargo reads every member's manifest (and checks
# that their declared targets exist) even to build one binary.
COPY Cargo.toml Cargo.lock ./
COPY proto proto
COPY crates crates
COPY src src
COPY benches benches
COPY examples examples
COPY tests tests
RUN RUSTFLAGS="-C target-feature=+crt-static" \
    cargo build --release --locked --target x86_64-unknown-linux-gnu -p alc --bin alc-server \
 && cp target/x86_64-unknown-linux-gnu/release/alc-server /alc-server

FROM gcr.io/distroless/static-debian12:nonroot
COPY --from=build /alc-server /usr/local/bin/alc-server
USER nonroot:nonroot
# gRPC, and Prometheus metrics (GET /metrics).
EXPOSE 50051 9464
ENV ALC_LISTEN=[::]:50051 ALC_LOG_FORMAT=json ALC_METRICS_LISTEN=[::]:9464
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 \
  CMD ["/usr/local/bin/alc-server", "--health-check"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/alc-server"]
