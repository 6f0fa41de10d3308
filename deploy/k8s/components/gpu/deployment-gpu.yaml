apiVersion: apps/v1
kind: Deployment
metadata:
  name: fp-serve
spec:
  template:
    spec:
      # GPU nodes are commonly tainted so that only pods asking for a GPU land there.
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: fp-serve
          env:
            - name: FP_DEVICE
              value: cuda
          # Extended resources such as nvidia.com/gpu need requests == limits; the CPU side feeds the
          # GPU (decode, history, batching) and stays Guaranteed too.
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 8Gi
              nvidia.com/gpu: 1
