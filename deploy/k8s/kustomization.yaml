# fp-serve on Kubernetes, CPU pods: `kubectl apply -k deploy/k8s` (the base as it is). Variants:
#   overlays/gpu             one nvidia.com/gpu per pod and the CUDA image
#   components/monitoring    PodMonitor + PrometheusRule (needs the Prometheus Operator CRDs)
#   components/models-pvc    checkpoints from a ReadOnlyMany volume instead of baked into the image
#   sim-eval/                an Indexed Job of sim workers for large evaluations (`kubectl create -k`)
# Your own overlay: resources [<path>/deploy/k8s/base], components [...], images [newName: registry].
# See docs/deploy.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
