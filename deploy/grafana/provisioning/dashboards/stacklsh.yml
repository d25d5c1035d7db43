# Dashboards from files: docker-compose.yml mounts deploy/grafana/dashboards there.
apiVersion: 1

providers:
  - name: stacklsh
    orgId: 1
    folder: stacklsh
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
