# A headless Service: gRPC keeps one HTTP/2 connection per client, so a
# ClusterIP (per-connection) Service would pin each client to one pod.
# Headless DNS returns every ready pod, for client-side round robin
# (grpc `dns:///alc-server:50051` with the round_robin policy) or for a
# gRPC-aware proxy in front.
#
# Affinity. Each replica caches the maps and graphs it answered on, and a
# robot may send its next request by reference to them (map_update,
# graph_update). Round robin sends the next call to another replica, which
# misses: it answers FAILED_PRECONDITION (MAP_NOT_FOUND / GRAPH_NOT_FOUND)
# and the client resends in full. The answers are still right, only with
# more full resends (with three replicas, about 2 calls in 3). To keep a
# robot on the replica holding its state, have the clients send their id
# as the `x-robot-id` header (alc_client::ClientConfig::robot_id; the
# Python example's --robot-id) and hash on it in front of the pods, as
# docker/envoy.yaml does (lb_policy RING_HASH, route hash_policy header
# x-robot-id). A pod that goes away moves only its robots, and one that
# joins (the HPA) takes about 1/n of them, each paying one miss.
#
# * Istio: a DestinationRule on this host. The sidecar balances each
#   request only for a ClusterIP Service (for a headless one it sends to
#   the pod the client resolved), so drop `clusterIP: None` below:
#
#     apiVersion: networking.istio.io/v1
#     kind: DestinationRule
#     metadata: { name: alc-server }
#     spec:
#       host: alc-server
#       trafficPolicy:
#         loadBalancer:
#           consistentHash: { httpHeaderName: x-robot-id }
#
# * Envoy Gateway: a BackendTrafficPolicy on the GRPCRoute to this Service:
#
#     apiVersion: gateway.envoyproxy.io/v1alpha1
#     kind: BackendTrafficPolicy
#     metadata: { name: alc-server }
#     spec:
#       targetRefs:
#         - { group: gateway.networking.k8s.io, kind: GRPCRoute, name: alc-server }
#       loadBalancer:
#         type: ConsistentHash
#         consistentHash:
#           type: Header
#           header: { name: x-robot-id }
apiVersion: v1
kind: Service
metadata:
  name: alc-server
  labels: { app.kubernetes.io/name: alc-server }
spec:
  clusterIP: None
  selector: { app.kubernetes.io/name: alc-server }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc }
    # For a ServiceMonitor (Prometheus Operator); plain scrape configs use
    # the pods' prometheus.io annotations (deployment.yaml).
    - { name: metrics, port: 9464, targetPort: metrics, appProtocol: http }
