# The fleet's Prometheus, provisioned at Grafana's start (docker-compose.yml mounts this folder
# at /etc/grafana/provisioning). The dashboard refers to it by its uid.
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
      timeInterval: 5s
