# Dashboards provisioned from files: deploy/grafana/dashboards/ is mounted read-only at /etc/grafana/dashboards.
apiVersion: 1
providers:
  - name: iarl
    orgId: 1
    folder: IARL
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
