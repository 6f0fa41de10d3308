apiVersion: apps/v1
kind: Deployment
metadata:
  name: fp-serve
spec:
  template:
    spec:
      containers:
        - name: fp-serve
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: flowpolicy-models
            readOnly: true
