"""A worker's metrics endpoint: served when its port is free, skipped (not fatal) when not."""

import socket
import urllib.request

from worker.metrics import Metrics


def test_metrics_are_served_and_a_busy_port_is_not_fatal():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    m = Metrics("hasher")
    m.classified.labels("hasher").inc(5)
    m.reject("scan", "nan")
    assert m.serve(port, host="127.0.0.1")
    body = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    assert 'stacklsh_points_classified_total{role="hasher"} 5.0' in body
    assert 'stacklsh_messages_rejected_total{key="scan",reason="nan",role="hasher"} 1.0' in body
    assert Metrics("learner").serve(port, host="127.0.0.1") is False  # in use: logged, the worker goes on
    assert Metrics("learner").serve(None) is False
