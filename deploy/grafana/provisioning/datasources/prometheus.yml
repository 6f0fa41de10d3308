# Grafana datasource provisioning for the compose stack: the Prometheus service of deploy/compose.yaml.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # Matches the scrape interval in deploy/prometheus/prometheus.yml, so $__rate_interval spans
      # at least four scrapes.
      timeInterval: 5s
