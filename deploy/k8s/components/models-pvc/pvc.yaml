apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: flowpolicy-models
  labels:
    app.kubernetes.io/name: fp-serve
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 5Gi
