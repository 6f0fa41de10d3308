# Checkpoints from a volume the server watches instead of baked into the image: a ReadOnlyMany claim
# mounted at /models (hides whatever the image has there) and `fp-serve --models-dir /models`. Every
# NAME.pt on the volume is model NAME; a new version goes live without a restart: write it beside,
# then rename it into place (`cp v2.pt /models/.door-open.pt.tmp && mv /models/.door-open.pt.tmp
# /models/door-open.pt`, from a pod that mounts the volume read-write). Running episodes finish on the
# version they started with; a file that fails the checks is refused and the old version goes on.
# The storage class must support ReadOnlyMany (NFS, CephFS, cloud file stores).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - pvc.yaml
patches:
  - path: deployment-models.yaml
  - target:
      kind: Deployment
      name: fp-serve
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/args/0
        value: --models-dir
      - op: replace
        path: /spec/template/spec/containers/0/args/1
        value: /models
