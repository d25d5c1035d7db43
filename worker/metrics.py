"""Prometheus metrics of the fleet (names as in DESIGN.md: unit suffixes, ``_total`` counters).

Every process has its own registry and endpoint: a worker serves it on ``--metrics-port``
(``stacklsh up`` gives each child one, from ``--metrics-base``), the gateway on its HTTP
port at ``/metrics``. One endpoint per process, not prometheus_client's multiprocess mode,
because the fleet's processes run on several hosts (compose, Kubernetes): Prometheus
scrapes each (deploy/prometheus/prometheus.yml), and a process gone is ``up == 0``.

Buckets: a 100k-point cloud takes a few hundred milliseconds on two cores and the budget of
a scan is 100 ms to 500 ms, so the latency buckets are dense from 5 ms to 1 s and sparse
up to 10 s.
"""

from __future__ import annotations

import logging

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

log = logging.getLogger(__name__)

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0)
#: the stages of Algorithm 1, timed apart ("hash" only with k-NN and majority tables: the linear
#: table hashes and scores in one pass, timed as "local")
STAGES = ("features", "hash", "local", "context", "total")


class Metrics:
    """The metric families, in a registry of their own (one per process, or per test)."""

    def __init__(self, role: str):
        self.role = role
        self.registry = r = CollectorRegistry()
        self.stage = Histogram("stacklsh_stage_seconds", "Seconds per stage of labelling one cloud", ["role", "stage"], buckets=LATENCY_BUCKETS, registry=r)
        self.latency = Histogram("stacklsh_scan_latency_seconds", "Seconds from a cloud's arrival to its labels, by entry (bus, http)", ["entry"], buckets=LATENCY_BUCKETS, registry=r)
        self.bus_lag = Histogram("stacklsh_bus_lag_seconds", "Seconds from a cloud's stamp to its arrival", ["role"], buckets=LATENCY_BUCKETS, registry=r)
        self.classified = Counter("stacklsh_points_classified_total", "Points labelled", ["role"], registry=r)
        self.trained = Counter("stacklsh_points_trained_total", "Labelled points sent to (hasher, gateway) or learned by (learner) the learners", ["role"], registry=r)
        self.rejected = Counter("stacklsh_messages_rejected_total", "Messages or requests refused, by key and reason", ["role", "key", "reason"], registry=r)
        self.dropped = Counter("stacklsh_scans_dropped_total", "Scans dropped unlabelled because a newer one was waiting", ["role"], registry=r)
        self.version = Gauge("stacklsh_model_version", "Version of the model this process labels or learns with", ["role"], registry=r)
        self.snapshot_age = Gauge("stacklsh_snapshot_age_seconds", "Seconds since this process last received (or published) a model part", ["role"], registry=r)
        self.updates = Counter("stacklsh_learner_updates_total", "Learner updates (row x learner) made", ["learner"], registry=r)
        self.published = Counter("stacklsh_snapshots_published_total", "Model parts published", ["learner"], registry=r)
        self.queue = Gauge("stacklsh_queue_depth", "Messages waiting, by queue", ["role", "queue"], registry=r)
        self.acknowledged = Counter("stacklsh_points_acknowledged_total", "Labelled points committed to the training log (acknowledged to their senders)", registry=r)
        self.lag_points = Gauge("stacklsh_learning_lag_points", "Labelled points in the training log a learner has not learned yet", ["learner"], registry=r)
        self.lag_seconds = Gauge("stacklsh_learning_lag_seconds", "Age of the oldest entry of the training log a learner has not learned yet", ["learner"], registry=r)
        self.learners_alive = Gauge("stacklsh_learners_alive", "Learners whose liveliness token is up (seen by the gateway)", registry=r)
        self.workers = Gauge("stacklsh_fleet_workers", "Workers of the fleet the gateway has seen, by role and state (answering, silent: its token up but no status answer for 3 s, gone: its token went away)",
                             ["role", "state"], registry=r)

    def reject(self, key: str, reason: str) -> None:
        self.rejected.labels(self.role, key, reason).inc()

    def serve(self, port: int | None, host: str = "127.0.0.1") -> bool:
        """Serve this registry on ``host:port`` (no-op without a port). A port in use is logged
        and the process goes on without an endpoint: metrics must never stop the work."""
        if not port:
            return False
        try:
            start_http_server(port, addr=host, registry=self.registry)
        except OSError as exc:
            log.error("cannot serve metrics on %s:%d (%s): going on without them", host, port, exc)
            return False
        return True
