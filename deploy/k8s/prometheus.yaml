# Prometheus: alerts.yml is deploy/prometheus/alerts.yml verbatim (tests/deploy checks it).
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: prometheus
data:
  prometheus.yml: |
    # Prometheus for the Kubernetes fleet: the same jobs as deploy/prometheus/prometheus.yml, by
    # Service DNS name (hashers, gateway) and StatefulSet pod name (learners, headless `learners`).
    global:
      scrape_interval: 5s
      evaluation_interval: 15s
      external_labels:
        fleet: stacklsh

    rule_files:
      - alerts.yml

    scrape_configs:
      - job_name: gateway
        metrics_path: /metrics
        static_configs:
          - targets: ["gateway:8000"]

      - job_name: hashers
        static_configs:
          - targets: ["hasher-0:9100", "hasher-1:9100"]

      - job_name: learners
        static_configs:
          - targets: ["learner-0-0.learners:9100", "learner-1-0.learners:9100", "learner-context-0.learners:9100"]

      - job_name: trainlog
        static_configs:
          - targets: ["trainlog-0.trainlog:9100"]
  alerts.yml: |
    # Alert rules of the fleet (deploy/README.md lists them). The budget of a scan is 100 ms to
    # 500 ms (worker/metrics.py): the p99 alert fires above its top.
    groups:
      - name: stacklsh
        rules:
          - alert: ScanLatencyP99OverBudget
            expr: histogram_quantile(0.99, sum by (le) (rate(stacklsh_scan_latency_seconds_bucket[5m]))) > 0.5
            for: 10m
            labels:
              severity: warning
            annotations:
              summary: "p99 scan-to-labels latency is {{ $value | humanizeDuration }}, over the 500 ms budget"
              description: "Over the last 5 minutes, 1% of the clouds took longer than 0.5 s from arrival to labels (bus and HTTP together). Add hashers or shrink the scans."

          - alert: ScansDropped
            expr: sum by (job, instance) (increase(stacklsh_scans_dropped_total[5m])) > 0
            for: 5m
            labels:
              severity: warning
            annotations:
              summary: "{{ $labels.instance }} dropped {{ $value | humanize }} scans unlabelled in 5 minutes"
              description: "A hasher's scan queue was full, so it dropped the oldest scan: the hashers cannot keep up with the sensors."

          - alert: LearnerDown
            expr: up{job="learners"} == 0
            for: 1m
            labels:
              severity: critical
            annotations:
              summary: "learner {{ $labels.instance }} is gone"
              description: "Prometheus cannot scrape the learner: its share of the codes (or the context rows) is not learned until it is back, and it resumes from its state on restart."

          - alert: SnapshotStale
            # only while labelled points flow: an idle fleet publishes nothing new, and that is fine
            expr: |
              max by (job, instance, role) (stacklsh_snapshot_age_seconds) > 300
              and on () sum(rate(stacklsh_points_trained_total[10m])) > 0
            for: 5m
            labels:
              severity: warning
            annotations:
              summary: "the model of {{ $labels.instance }} ({{ $labels.role }}) is {{ $value | humanizeDuration }} old while training data flows"
              description: "No model part has been received (hashers, gateway) or published (learners) for over 5 minutes although labelled points are being trained: a learner is stuck or the model key is not reaching this process."

          - alert: LearningLag
            # a learner more than a minute behind the training log: what it lacks is safe in the log
            # and comes again, but the live model does not have it yet
            expr: max by (learner) (stacklsh_learning_lag_seconds) > 60
            for: 5m
            labels:
              severity: warning
            annotations:
              summary: "learner {{ $labels.learner }} is {{ $value | humanizeDuration }} behind the training log"
              description: "The oldest labelled cloud acknowledged to its sender that this learner has not learned is over a minute old: the learner is down, stuck or too slow for the labelled stream. Nothing is lost (the log keeps the entries until every learner has learned them)."

          - alert: TrainingLogDown
            expr: up{job="trainlog"} == 0
            for: 1m
            labels:
              severity: critical
            annotations:
              summary: "the training log {{ $labels.instance }} is gone"
              description: "Labelled clouds are not acknowledged (POST /v1/train answers 503) until it is back; what it committed is on its volume."

          - alert: WorkerSilent
            # its liveliness token is up but its status has not come for 3 s: stopped, hung or
            # starved; a learner's or hasher's session is given up within a second, so this is
            # most often the training log
            expr: max by (role) (stacklsh_fleet_workers{state="silent"}) > 0
            for: 30s
            labels:
              severity: warning
            annotations:
              summary: "{{ $value }} {{ $labels.role }} worker(s) of the fleet do not answer"
              description: "The gateway has heard no status from them for over 3 s though they have not left the bus: a process stopped, hung or starved of CPU. GET /v1/model (workers) names them."

          - alert: WorkerGone
            expr: max by (role) (stacklsh_fleet_workers{state="gone"}) > 0
            for: 1m
            labels:
              severity: warning
            annotations:
              summary: "{{ $value }} {{ $labels.role }} worker(s) of the fleet are gone"
              description: "Their liveliness tokens went away and have not come back: dead, stopped past their lease, or their host is cut off. Scans go on being labelled by the model the fleet has; what they would learn waits in the training log. GET /v1/model (workers) names them."
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: prometheus
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: prometheus
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/component: prometheus
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: prometheus
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
        runAsGroup: 65534
        fsGroup: 65534
      containers:
        - name: prometheus
          image: prom/prometheus:v2.53.0
          args: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus", "--storage.tsdb.retention.time=15d"]
          ports:
            - name: web
              containerPort: 9090
          readinessProbe:
            httpGet:
              path: /-/ready
              port: web
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: config
              mountPath: /etc/prometheus
              readOnly: true
            - name: data
              mountPath: /prometheus
      volumes:
        - name: config
          configMap:
            name: prometheus
        - name: data
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: prometheus
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: prometheus
spec:
  selector:
    app.kubernetes.io/component: prometheus
  ports:
    - name: web
      port: 9090
      targetPort: web
