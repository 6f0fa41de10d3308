# Checkpoints from a volume instead of baked into the image: a ReadOnlyMany claim mounted at /models
# (hides whatever the image has there). Fill the volume once, e.g. from a pod that mounts it
# read-write; the storage class must support ReadOnlyMany (NFS, CephFS, cloud file stores).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - pvc.yaml
patches:
  - path: deployment-models.yaml
