"""A real Prometheus scrapes a running fleet; the p99 scan latency is read back through its
HTTP query API. Prometheus is Debian's package (.ci/run installs it when missing)."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import urllib.parse
import urllib.request

import pytest

from stacklsh.model import StackedLSHClassifier
from stacklsh.snapshot import save_model
from stacklsh.synthetic import street_scene
from worker.localfleet import free_port, free_port_range, running_fleet
from worker.messages import encode_cloud
from worker.metrics import LATENCY_BUCKETS

PROMETHEUS = shutil.which("prometheus")
pytestmark = pytest.mark.skipif(PROMETHEUS is None, reason="no prometheus binary (apt-get install prometheus; .ci/run does)")

P99 = 'histogram_quantile(0.99, sum by (le) (rate(stacklsh_scan_latency_seconds_bucket{entry="bus"}[1m])))'


def query(port: int, expr: str):
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as r:
        doc = json.loads(r.read())
    assert doc["status"] == "success", doc
    return doc["data"]["result"]


def test_prometheus_reads_the_p99_scan_latency_of_a_running_fleet(tmp_path):
    # any model will do: C=0.001 and 2 folds fit in 6 s where the defaults and 3 folds take 19 s
    model = StackedLSHClassifier(bits=4, folds=2, C=0.001, features="paper").fit(*street_scene(15_000, seed=1))
    save_model(model, tmp_path / "model.slh")
    metrics_base = free_port_range(5)  # 2 shards, the context learner, the training log, 1 hasher
    with running_fleet(tmp_path, "prom", features=None, bits=None, model=str(tmp_path / "model.slh"), metrics_base=metrics_base, shards=2) as fleet:
        c = fleet.client
        c.wait_for(lambda: c.get("/readyz")[0] == 200, 60, f"the fleet\n{fleet.log()}")
        workers = [f"127.0.0.1:{p}" for p in range(metrics_base, metrics_base + 5)]
        config = {
            "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
            "scrape_configs": [
                {"job_name": "gateway", "static_configs": [{"targets": [c.http]}]},
                {"job_name": "workers", "static_configs": [{"targets": workers}]},
            ],
        }
        (tmp_path / "prometheus.yml").write_text(json.dumps(config))  # JSON is YAML
        port = free_port()
        prom = subprocess.Popen(
            [PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
             f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"],
            stdout=subprocess.DEVNULL, stderr=open(tmp_path / "prometheus.log", "wb"),
        )
        try:
            last_up = []  # what Prometheus last said of its targets: the message names any not up

            def targets_up():
                try:
                    result = query(port, "up")
                except OSError:
                    return None
                last_up[:] = [(r["metric"].get("instance"), r["value"][1]) for r in result]
                return len(result) == 6 and all(r["value"][1] == "1" for r in result) and result

            try:
                c.wait_for(targets_up, 60, "Prometheus to scrape all six targets")
            except TimeoutError as exc:
                raise TimeoutError(f"{exc}: up was {last_up}\n{(tmp_path / 'prometheus.log').read_text()}\n{fleet.log()}") from None
            points = street_scene(10_000, seed=5)[0]
            scans = 0

            def scan():
                nonlocal scans
                c.scan("prom", scans, points)
                assert c.labels("prom", scans, timeout=60) is not None, fleet.log()
                scans += 1

            for i in range(20):  # real traffic: scans over the bus, and classify over HTTP
                scan()
                if i % 5 == 0:
                    assert c.post("/v1/classify", encode_cloud("prom-http", i, points), "application/msgpack")[0] == 200

            def p99():
                result = query(port, P99)
                value = float(result[0]["value"][1]) if result else math.nan
                if math.isfinite(value) and value > 0:
                    return value
                # a rate needs the counts to grow between two scrapes: 20 quick scans may all
                # land before the first scrape that holds the histogram
                scan()
                return None

            seconds = c.wait_for(p99, 30, "a p99 latency from Prometheus")
            assert 0 < seconds <= LATENCY_BUCKETS[-1]  # a quantile of the histogram's buckets, in seconds
            def classified():  # the next scrape brings the last scans in
                result = query(port, 'sum(stacklsh_points_classified_total{role="hasher"})')
                return result and float(result[0]["value"][1]) == scans * len(points)

            c.wait_for(classified, 10, "every labelled point to be counted")
            stages = {r["metric"]["stage"] for r in query(port, 'stacklsh_stage_seconds_count{role="hasher"}')}
            # a linear table hashes and scores in one pass, timed as "local"
            assert stages == {"features", "local", "context", "total"}
        finally:
            prom.terminate()
            prom.wait(timeout=30)
