# Prometheus configuration for the compose stack (deploy/compose.yaml). On Kubernetes the
# Prometheus Operator scrapes through deploy/k8s/components/monitoring instead.
global:
  # A control step is 33 ms at 30 Hz: scrape often enough that a bad minute shows as a bad minute.
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s
  external_labels:
    stack: flowpolicy

rule_files:
  - rules/*.yml

scrape_configs:
  # Every fp-serve replica: Docker's DNS answers the service name with one A record per container,
  # so `docker compose up --scale fp-serve=N` (without a host port) is scraped without edits.
  - job_name: fp-serve
    metrics_path: /metrics
    dns_sd_configs:
      - names: [fp-serve]
        type: A
        port: 9090
        refresh_interval: 15s

  - job_name: prometheus
    static_configs:
      - targets: [localhost:9090]
