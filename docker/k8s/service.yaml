# A headless Service: gRPC keeps one HTTP/2 connection per client, so a
# ClusterIP (per-connection) Service would pin each client to one pod.
# Headless DNS returns every ready pod, for client-side round robin
# (grpc `dns:///alc-server:50051` with the round_robin policy) or for a
# gRPC-aware proxy in front.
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
