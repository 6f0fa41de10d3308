# A large evaluation against the fp-serve Service of the same namespace: an Indexed Job, one seed
# range per index. Jobs are one-shot: start a run with `kubectl create -k deploy/k8s/sim-eval`,
# read it with `kubectl logs -l job-name=sim-eval --prefix`, delete it before the next run.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: flowpolicy
    includeSelectors: false
    includeTemplates: true
resources:
  - job.yaml
