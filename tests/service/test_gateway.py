"""The gateway's access control and limits, in process, on a real Zenoh router on loopback."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient

from service.gateway import create_app
from service.settings import GatewaySettings
from stacklsh.synthetic import street_scene
from worker.bus import Keys, open_session, zenoh_config
from worker.messages import decode_cloud, encode_cloud

MSGPACK = "application/msgpack"
TOKEN = "s3cret-token"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def bus():
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=[endpoint])):
        yield endpoint


@pytest.fixture
def received(bus):
    """Training clouds that reach the bus (key, decoded cloud)."""
    got, lock = [], threading.Lock()
    with open_session(bus) as session:
        def take(sample):
            with lock:
                got.append((str(sample.key_expr), decode_cloud(sample.payload.to_bytes(), require_labels=True)))

        sub = session.declare_subscriber(Keys("gw").train("**"), take)
        time.sleep(0.3)
        yield got
        sub.undeclare()


def _client(bus, **settings):
    app = create_app(GatewaySettings(connect=bus, prefix="gw", **settings))
    return TestClient(app)


def _labelled(n=500):
    points, labels = street_scene(n, seed=3)
    return points, labels, encode_cloud("tile", 1, points, labels)


def test_train_needs_the_token_and_nothing_reaches_the_bus_without_it(bus, received):
    points, labels, body = _labelled()
    with _client(bus, api_token=TOKEN) as client:
        r = client.post("/v1/train", content=body, headers={"Content-Type": MSGPACK})
        assert r.status_code == 401 and r.json()["detail"]["reason"] == "unauthorised"
        assert r.headers["www-authenticate"] == "Bearer"
        r = client.post("/v1/train", content=body, headers={"Content-Type": MSGPACK, "Authorization": "Bearer wrong"})
        assert r.status_code == 401
        time.sleep(0.5)
        assert received == []
        r = client.post("/v1/train?sensor=van", content=body, headers={"Content-Type": MSGPACK, "Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200, r.text
        assert r.json() == {"accepted": int((labels != 255).sum()), "points": len(points), "key": "gw/train/van"}
        deadline = time.monotonic() + 5
        while not received and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(received) == 1
        key, cloud = received[0]
        assert key == "gw/train/van" and np.array_equal(cloud.labels, labels) and np.allclose(cloud.points, points)
        metrics = client.get("/metrics").text
        assert 'stacklsh_messages_rejected_total{key="http_train",reason="unauthorised",role="gateway"} 2.0' in metrics


def test_classify_is_open_unless_guarded(bus):
    points, _, _ = _labelled()
    body = encode_cloud("scan", 1, points)
    with _client(bus, api_token=TOKEN) as client:
        assert client.post("/v1/classify", content=body, headers={"Content-Type": MSGPACK}).status_code == 503  # open: no model yet
    with _client(bus, api_token=TOKEN, guard_classify=True) as client:
        assert client.post("/v1/classify", content=body, headers={"Content-Type": MSGPACK}).status_code == 401
        r = client.post("/v1/classify", content=body, headers={"Content-Type": MSGPACK, "Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 503


def test_without_a_token_train_is_open_with_a_warning(bus, received, caplog):
    _, _, body = _labelled()
    with caplog.at_level("WARNING"), _client(bus) as client:
        assert client.post("/v1/train", content=body, headers={"Content-Type": MSGPACK}).status_code == 200
    assert any("STACKLSH_API_TOKEN is not set" in m for m in caplog.messages)


def test_oversized_bodies_and_point_counts_get_413_and_the_gateway_keeps_serving(bus):
    with _client(bus, max_body_bytes=100_000, max_points=1000) as client:
        r = client.post("/v1/classify", content=b"\0" * 120_000, headers={"Content-Type": "application/octet-stream"})
        assert r.status_code == 413 and "limit" in r.json()["detail"]["message"]
        points, _ = street_scene(2000, seed=4)
        r = client.post("/v1/classify", content=encode_cloud("big", 1, points), headers={"Content-Type": MSGPACK})
        assert r.status_code == 413 and "2,000 points" in r.json()["detail"]["message"]
        assert client.get("/healthz").status_code == 200
        r = client.post("/v1/classify", content=b"[1, 2", headers={"Content-Type": "application/json"})
        assert r.status_code == 400 and r.json()["detail"]["reason"] == "not_json"


def test_json_clouds_as_lists_or_as_the_array_map_in_base64(bus):
    import base64
    import json

    points, _ = street_scene(300, seed=6)
    as_lists = json.dumps({"frame": "j", "seq": 1, "points": points.tolist()})
    as_map = json.dumps({"frame": "j", "seq": 1, "points": {"dtype": "<f4", "shape": [300, 3], "data": base64.b64encode(points.tobytes()).decode()}})
    bad = json.dumps({"frame": "j", "seq": 1, "points": {"dtype": "<f4", "shape": [300, 3], "data": "not base64!"}})
    with _client(bus) as client:
        for body in (as_lists, as_map):  # decoded alike: no model yet, so both reach the model check
            r = client.post("/v1/classify", content=body, headers={"Content-Type": "application/json"})
            assert r.status_code == 503, r.text
        r = client.post("/v1/classify", content=bad, headers={"Content-Type": "application/json"})
        assert r.status_code == 400 and "base64" in r.json()["detail"]["message"]
