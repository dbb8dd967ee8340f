# Three alc-server replicas behind Envoy, which balances gRPC per request
# (HTTP/2-aware) and health-checks each replica with the gRPC health
# protocol. Envoy hashes the `x-robot-id` header onto the replicas
# (envoy.yaml, RING_HASH), so each robot keeps reaching the replica that
# holds its map and graph and may send them by reference; calls without
# the header are spread at random, and answer the same, with more misses
# and full resends.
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
      # Prometheus metrics (GET /metrics) of each replica, on the compose
      # network (alc:9464); not published, as there are several replicas.
      ALC_METRICS_LISTEN: "[::]:9464"
      ALC_LOG_FORMAT: json
      ALC_MAX_JOBS: "2"
      ALC_QUEUE: "4"
      # Each replica's cache of the maps and graphs it answered on, for
      # requests that refer to them by digest (default: 256 MiB each, or
      # 1/16 of the container's memory when less).
      ALC_MAP_CACHE_BYTES: 128MiB
      ALC_GRAPH_CACHE_BYTES: 128MiB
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
