# Grafana dashboard provisioning: loads every JSON file under the mounted dashboards folder.
apiVersion: 1
providers:
  - name: flowpolicy
    folder: FlowPolicy
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/flowpolicy
      foldersFromFilesStructure: false
