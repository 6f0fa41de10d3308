# job label = the pods' app.kubernetes.io/name ("fp-serve"), the job the alert rules and the
# dashboard select on, the same as in the compose stack.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: fp-serve
  labels:
    app.kubernetes.io/name: fp-serve
spec:
  jobLabel: app.kubernetes.io/name
  selector:
    matchLabels:
      app.kubernetes.io/name: fp-serve
  podMetricsEndpoints:
    - port: metrics
      path: /metrics
      interval: 5s
      scrapeTimeout: 4s
