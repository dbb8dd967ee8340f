# Voluntary disruptions (node drains, upgrades) keep at least two replicas.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: alc-server
spec:
  minAvailable: 2
  selector:
    matchLabels: { app.kubernetes.io/name: alc-server }
