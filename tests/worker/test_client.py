"""The scan client (worker.client.FleetClient) against a real Zenoh router on loopback: a scan
put while the router is away is not dropped without a word. It is held and put once the
router is back (or, older than ``hold_s`` by then, counted unsent); without holding, it is
refused and counted (NotSent)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from worker.bus import open_router
from worker.client import FleetClient, NotSent
from worker.localfleet import free_port
from worker.messages import decode_cloud


def _until(predicate, what: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def _router(endpoint: str):
    return open_router([endpoint])


def _gone(client: FleetClient) -> None:
    _until(lambda: not list(client.session.info.routers_zid()), "the client to see its router gone")


def _back(client: FleetClient) -> None:
    _until(lambda: list(client.session.info.routers_zid()), "the client back on its router (its retry: 0.1 s, then every half second)")


def test_a_scan_while_the_router_is_away_is_refused_and_counted_and_sent_once_it_is_back():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    points = np.zeros((10, 3), np.float32)
    router = _router(endpoint)
    with FleetClient(endpoint, prefix="client-test", hold_s=0) as client:
        try:
            heard = []
            router.declare_subscriber("client-test/scan/**", lambda sample: heard.append(str(sample.key_expr)))
            client.scan("lidar", 1, points, sensor="lidar")
            _until(lambda: heard, "the scan heard by the router")
            router.close()
            _gone(client)
            with pytest.raises(NotSent, match="scan lidar/2 not sent: no router is connected"):
                client.scan("lidar", 2, points, sensor="lidar")
            assert client.unsent == 1
            router = _router(endpoint)  # back on the same endpoint
            _back(client)
            client.scan("lidar", 3, points, sensor="lidar")
            assert client.unsent == 1
        finally:
            router.close()


def test_scans_put_while_the_router_is_away_are_held_and_put_in_order_once_it_is_back():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    points = np.zeros((10, 3), np.float32)
    router = _router(endpoint)
    with FleetClient(endpoint, prefix="client-test", hold_s=30.0) as client:
        try:
            router.close()
            _gone(client)
            for seq in (1, 2, 3):
                client.scan("lidar", seq, points, sensor="lidar")  # no error: held
            assert client.held == 3 and client.unsent == 0
            router = _router(endpoint)
            heard, probes = [], []
            router.declare_subscriber("client-test/scan/**", lambda sample: heard.append(decode_cloud(sample.payload.to_bytes()).seq))
            router.declare_subscriber("client-test/probe", lambda sample: probes.append(1))
            _back(client)
            # a probe on a key of its own until the router hears one: its subscribers have reached the client
            _until(lambda: client.put_raw("client-test/probe", b"") or probes, "a probe heard by the router")
            client.scan("lidar", 4, points, sensor="lidar")
            _until(lambda: len(heard) == 4, f"the held scans and the new one heard: {heard}")
            assert heard == [1, 2, 3, 4] and client.unsent == 0
        finally:
            router.close()


def test_a_held_scan_older_than_hold_s_is_counted_unsent_not_put():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(endpoint)
    with FleetClient(endpoint, prefix="client-test", hold_s=0.2) as client:
        router.close()
        _gone(client)
        held_at = client.scan("lidar", 1, np.zeros((10, 3), np.float32), sensor="lidar")
        _until(lambda: time.perf_counter() - held_at > client.hold_s, "the held scan older than hold_s")
        client.scan("lidar", 2, np.zeros((10, 3), np.float32), sensor="lidar")  # the first, held past 0.2 s, is given up
        assert client.held == 2 and client.unsent == 1
