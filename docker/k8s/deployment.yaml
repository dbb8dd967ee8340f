# alc-server: stateless replicas with native gRPC liveness and readiness
# probes (grpc.health.v1; Kubernetes >= 1.24). Readiness turns false as soon
# as a pod starts shutting down (health reports NOT_SERVING), so the Service
# stops sending it requests while in-flight ones drain within the grace
# period.
#
# With TLS (ALC_TLS_CERT/ALC_TLS_KEY from a Secret), kubelet's gRPC probes
# cannot check the TLS port: set ALC_HEALTH_LISTEN to "[::]:50052" and point
# both probes at port 50052, which serves health alone in plaintext.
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
            - { name: ALC_LOG_FORMAT, value: json }
            - { name: ALC_GRACE_PERIOD, value: "15" }
            - { name: ALC_MAX_JOBS, value: "2" }
            - { name: ALC_QUEUE, value: "4" }
          ports:
            - { name: grpc, containerPort: 50051 }
          readinessProbe:
            grpc: { port: 50051, service: alc.v1.ActiveLoopClosure }
            periodSeconds: 5
            failureThreshold: 1
          livenessProbe:
            grpc: { port: 50051 }
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: { cpu: "2", memory: 512Mi }
            limits: { memory: 2Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
