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
