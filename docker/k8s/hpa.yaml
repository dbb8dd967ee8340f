# Planning is CPU-bound: scale on CPU.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: alc-server
spec:
  scaleTargetRef: { apiVersion: apps/v1, kind: Deployment, name: alc-server }
  minReplicas: 3
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: { type: Utilization, averageUtilization: 70 }
