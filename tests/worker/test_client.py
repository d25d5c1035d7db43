"""The scan client (worker.client.FleetClient) against a real Zenoh router on loopback: a scan
put while the router is away is refused and counted (NotSent), not dropped without a word,
and scans go out again once the router is back."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh

from worker.bus import zenoh_config
from worker.client import FleetClient, NotSent
from worker.localfleet import free_port


def _until(predicate, what: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_a_scan_while_the_router_is_away_is_refused_and_counted_and_sent_once_it_is_back():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    points = np.zeros((10, 3), np.float32)
    router = zenoh.open(zenoh_config(mode="router", listen=[endpoint]))
    with FleetClient(endpoint, prefix="client-test") as client:
        try:
            heard = []
            router.declare_subscriber("client-test/scan/**", lambda sample: heard.append(str(sample.key_expr)))
            client.scan("lidar", 1, points, sensor="lidar")
            _until(lambda: heard, "the scan heard by the router")
            router.close()
            _until(lambda: not list(client.session.info.routers_zid()), "the client to see its router gone")
            with pytest.raises(NotSent, match="scan lidar/2 not sent: no router is connected"):
                client.scan("lidar", 2, points, sensor="lidar")
            assert client.unsent == 1
            router = zenoh.open(zenoh_config(mode="router", listen=[endpoint]))  # back on the same endpoint
            _until(lambda: list(client.session.info.routers_zid()), "the client back on its router (its retry: 0.1 s, then every second)")
            client.scan("lidar", 3, points, sensor="lidar")
            assert client.unsent == 1
        finally:
            router.close()
