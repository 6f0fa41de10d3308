# Prometheus Operator objects: a PodMonitor scraping every fp-serve pod's `metrics` port and the
# project's alert and recording rules as a PrometheusRule. Needs the monitoring.coreos.com CRDs.
# Your Prometheus must select them: kube-prometheus-stack, for one, selects only objects labelled
# `release: <its release name>` unless told otherwise (add that label in your overlay).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - podmonitor.yaml
  - prometheusrule.yaml
