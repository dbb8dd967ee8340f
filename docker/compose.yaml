# Three alc-server replicas behind Envoy, which balances gRPC per request
# (HTTP/2-aware, round robin) and health-checks each replica with the gRPC
# health protocol.
#
#   docker compose -f docker/compose.yaml up --build
#   grpcurl -plaintext -d @ localhost:50051 alc.v1.ActiveLoopClosure/ComputeTarget \
#     < examples/requests/compute_target.json
services:
  alc:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    deploy:
      replicas: 3
    environment:
      ALC_LISTEN: "[::]:50051"
      ALC_LOG_FORMAT: json
      ALC_MAX_JOBS: "2"
      ALC_QUEUE: "4"
    stop_grace_period: 15s
  lb:
    image: envoyproxy/envoy:v1.31-latest
    command: ["envoy", "-c", "/etc/envoy/envoy.yaml"]
    volumes:
      - ./envoy.yaml:/etc/envoy/envoy.yaml:ro
    ports:
      - "50051:50051"
    depends_on:
      - alc
