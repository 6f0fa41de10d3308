# fp-serve on GPU nodes: `kubectl apply -k deploy/k8s/overlays/gpu`
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
components:
  - ../../components/gpu
