"""The README's picture: a local fleet under traffic, scraped by a real Prometheus, and
Prometheus's graph of the p99 scan-to-labels latency taken in headless Chromium.

    python -m bench.prometheus_shot [--seconds 90] [--out docs/prometheus-p99.png]

Needs the ``prometheus`` and ``chromium`` binaries (Debian packages). Grafana is not
packaged for Debian, so the dashboard (deploy/grafana) cannot be shown running here.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path

from stacklsh.configs import BEST
from stacklsh.snapshot import save_model
from stacklsh.synthetic import street_scene
from worker.localfleet import free_port, running_fleet

P99 = 'histogram_quantile(0.99, sum by (le) (rate(stacklsh_scan_latency_seconds_bucket{entry="bus"}[30s])))'


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.prometheus_shot", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=90.0, help="seconds of traffic (default: %(default)s)")
    parser.add_argument("--rate", type=float, default=2.0, help="scans per second (default: %(default)s)")
    parser.add_argument("--points", type=int, default=30_000, help="points per scan (default: %(default)s)")
    parser.add_argument("--out", default="docs/prometheus-p99.png")
    args = parser.parse_args(argv)
    prometheus, chromium = shutil.which("prometheus"), shutil.which("chromium") or shutil.which("chromium-browser")
    if not prometheus or not chromium:
        print("needs the prometheus and chromium binaries (apt-get install prometheus chromium)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        model = BEST.estimator()
        model.fit(*street_scene(30_000, seed=1))
        save_model(model, tmp / "model.slh")
        base = free_port()
        with running_fleet(tmp, "shot", features=None, bits=None, model=str(tmp / "model.slh"), metrics_base=base, timeout=120) as fleet:
            c = fleet.client
            c.wait_for(lambda: c.get("/readyz")[0] == 200, 120, "the fleet")
            config = {"global": {"scrape_interval": "2s"}, "scrape_configs": [
                {"job_name": "gateway", "static_configs": [{"targets": [c.http]}]},
                {"job_name": "workers", "static_configs": [{"targets": [f"127.0.0.1:{p}" for p in range(base, base + 4)]}]},
            ]}
            (tmp / "prometheus.yml").write_text(json.dumps(config))
            port = free_port()
            prom = subprocess.Popen([prometheus, f"--config.file={tmp / 'prometheus.yml'}", f"--storage.tsdb.path={tmp / 'tsdb'}",
                                     f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"])
            try:
                scans = [street_scene(args.points, seed=40 + i)[0] for i in range(3)]
                print(f"traffic: {args.points:,}-point scans at {args.rate:g} Hz for {args.seconds:g} s")
                start, i = time.monotonic(), 0
                while time.monotonic() - start < args.seconds:
                    c.scan("shot", i, scans[i % 3])
                    c.labels("shot", i, timeout=10)
                    i += 1
                    time.sleep(max(0.0, start + i / args.rate - time.monotonic()))
                time.sleep(4)
                query = urllib.parse.urlencode({"g0.expr": P99, "g0.tab": "0", "g0.range_input": f"{max(2, int(args.seconds / 60) + 1)}m"})
                Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--window-size=1400,900",
                                "--virtual-time-budget=15000", f"--screenshot={Path(args.out).resolve()}", f"http://127.0.0.1:{port}/graph?{query}"],
                               check=True, capture_output=True, timeout=120)
            finally:
                prom.terminate()
                prom.wait(timeout=30)
    print(f"screenshot written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
