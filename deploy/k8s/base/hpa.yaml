# Scales on CPU, which every cluster with metrics-server reports; on a CPU pod inference is the CPU
# load. To scale on queue depth instead (the better signal on GPUs), expose flowpolicy_queue_depth
# through prometheus-adapter and use a Pods metric (docs/deploy.md).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: fp-serve
  labels:
    app.kubernetes.io/name: fp-serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: fp-serve
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 60
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # Slow to shrink: each removal drains streams, and robots reconnect mid-episode.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
