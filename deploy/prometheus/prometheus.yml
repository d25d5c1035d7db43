# Prometheus for the compose fleet (docker-compose.yml): every process has its own endpoint,
# scraped by its compose service name. A process gone is `up == 0` (alert LearnerDown).
global:
  scrape_interval: 5s
  evaluation_interval: 15s
  external_labels:
    fleet: stacklsh

rule_files:
  - alerts.yml

scrape_configs:
  # the HTTP gateway serves its metrics at /metrics on its HTTP port
  - job_name: gateway
    metrics_path: /metrics
    static_configs:
      - targets: ["gateway:8000"]

  # `stacklsh hasher --metrics-port 9100`
  - job_name: hashers
    static_configs:
      - targets: ["hasher-0:9100", "hasher-1:9100"]

  # `stacklsh learner --metrics-port 9100`: the code shards and the context learner
  - job_name: learners
    static_configs:
      - targets: ["learner-0:9100", "learner-1:9100", "learner-context:9100"]

  # `stacklsh trainlog --metrics-port 9100`: points acknowledged, each learner's lag
  - job_name: trainlog
    static_configs:
      - targets: ["trainlog:9100"]
