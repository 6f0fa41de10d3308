# Voluntary disruptions (node drains, upgrades) take one fp-serve pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: fp-serve
  labels:
    app.kubernetes.io/name: fp-serve
spec:
  maxUnavailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: fp-serve
