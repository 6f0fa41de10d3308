# One NVIDIA GPU per fp-serve pod, the CUDA image, --device cuda. Needs the NVIDIA device plugin
# (or GPU operator) on the nodes. Used by overlays/gpu; add to your own overlay with
#   components: [<path>/deploy/k8s/components/gpu]
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
images:
  - name: flowpolicy-serving
    newTag: cuda
patches:
  - path: deployment-gpu.yaml
