# alc-server: replicas with native gRPC liveness and readiness probes
# (grpc.health.v1; Kubernetes >= 1.24). Readiness turns false as soon as a
# pod starts shutting down (health reports NOT_SERVING), so the Service
# stops sending it requests while in-flight ones drain within the grace
# period.
#
# Any replica answers any call right: a request carries the map and graph
# in full, or by reference (digest) to a state some replica answered on
# before. Each replica caches only the states it answered on (in memory,
# lost on restart), so a reference that reaches another replica misses
# (FAILED_PRECONDITION, MAP_NOT_FOUND / GRAPH_NOT_FOUND) and the client
# resends it in full: right answers, one more round trip. For references to
# hit, route each robot to the same replica: see service.yaml (consistent
# hashing on the `x-robot-id` header in a mesh or gateway).
#
# With TLS (ALC_TLS_CERT/ALC_TLS_KEY from a Secret), kubelet's gRPC probes
# cannot check the TLS port: set ALC_HEALTH_LISTEN to "[::]:50052" and point
# both probes at port 50052, which serves health alone in plaintext.
#
# Metrics: each pod serves Prometheus metrics on port 9464 (`metrics`,
# plain HTTP, GET /metrics), announced by the prometheus.io/* annotations
# that Prometheus' kubernetes_sd pod scrape configs (and most agents) read.
# With the Prometheus Operator, a PodMonitor on port `metrics` does the same.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: alc-server
  labels: { app.kubernetes.io/name: alc-server }
spec:
  replicas: 3
  selector:
    matchLabels: { app.kubernetes.io/name: alc-server }
  template:
    metadata:
      labels: { app.kubernetes.io/name: alc-server }
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
      containers:
        - name: alc-server
          image: alc-server:latest
          args: []
          env:
            - { name: ALC_LISTEN, value: "[::]:50051" }
            - { name: ALC_METRICS_LISTEN, value: "[::]:9464" }
            - { name: ALC_LOG_FORMAT, value: json }
            - { name: ALC_GRACE_PERIOD, value: "15" }
            - { name: ALC_MAX_JOBS, value: "2" }
            - { name: ALC_QUEUE, value: "4" }
            # Each replica's cache of recent maps and graph states, for
            # requests that refer to them by digest (least recently used
            # out first; a map counts 3 bytes per cell). Default: 256 MiB
            # each, or 1/16 of the memory limit when less (128 MiB here).
            # Counted in the memory limit below.
            - { name: ALC_MAP_CACHE_BYTES, value: 128MiB }
            - { name: ALC_GRAPH_CACHE_BYTES, value: 128MiB }
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: metrics, containerPort: 9464 }
          readinessProbe:
            grpc: { port: 50051, service: alc.v1.ActiveLoopClosure }
            periodSeconds: 5
            failureThreshold: 1
          livenessProbe:
            grpc: { port: 50051 }
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 3
          # The memory limit holds the planning budget (ALC_MAX_MEMORY,
          # default 3/4 of the limit: 1.5 GiB), the two state caches
          # (2 x 128 MiB) and 256 MiB for the binary, connections and
          # messages in flight. Raising a cache: raise the limit by as
          # much, or set ALC_MAX_MEMORY lower.
          resources:
            requests: { cpu: "2", memory: 512Mi }
            limits: { memory: 2Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
