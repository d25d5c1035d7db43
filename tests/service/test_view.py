"""The viewer's endpoints (GET /, /v1/view, /v1/view/events, /v1/view/scan) on a real Zenoh
router on loopback: scans and their labels on the bus become the latest cloud of each sensor,
thinned for display only; hostile or stray messages are counted and change nothing; the token
guards the clouds. The page itself, in a browser: test_viewer_browser.py."""

from __future__ import annotations

import json
import struct
import threading

import httpx2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from gateway_helpers import served, wait_on_the_bus, wait_until_ready

from bench.rigs import serving_model, wait_until
from service.gateway import create_app
from service.settings import GatewaySettings
from stacklsh.display import class_colours
from stacklsh.synthetic import street_scene
from worker.bus import BLOCK, Keys, open_session
from worker.messages import encode_cloud, encode_labels, encode_pointcloud2, ros_header

PREFIX = "view"
KEYS = Keys(PREFIX)
TOKEN = "view-token"
MSGPACK = "application/msgpack"


def parse_frame(data: bytes):
    """The binary answer of GET /v1/view/scan: its JSON head, points (k x 3) and labels (k)."""
    (length,) = struct.unpack_from("<I", data)
    head = json.loads(data[4:4 + length])
    k, at = head["shown"], 4 + length
    assert at % 4 == 0 and len(data) == at + 13 * k
    return head, np.frombuffer(data, "<f4", 3 * k, at).reshape(k, 3), np.frombuffer(data, np.uint8, k, at + 12 * k)


def _client(bus, **settings):
    return TestClient(create_app(GatewaySettings(connect=bus, prefix=PREFIX, **settings)))


def _seen(client, sensor):
    """Wait until the gateway holds a scan of ``sensor`` for its labels (not a fixed sleep: the
    scan's decoding may lag on a busy machine, and labels of a scan not seen are dropped)."""
    viewer = client.app.state.gateway.viewer
    wait_until(lambda: viewer.pending(sensor), f"the scan of {sensor} is not held for its labels")


def _sensor(client, name):
    return next((s for s in client.get("/v1/view").json()["sensors"] if s["sensor"] == name), None)


@pytest.fixture
def bus_session(bus):
    with open_session(bus) as session:
        yield session


def _put(session, key, payload):
    session.put(key, payload, congestion_control=BLOCK)


def test_a_labelled_scan_is_shown_whole_or_thinned_and_counted_from_its_labels(bus, bus_session):
    points, truth = street_scene(5000, seed=2)
    with _client(bus, view_points=1000) as client:
        wait_on_the_bus(bus_session, KEYS)  # the gateway's subscriptions have reached the router
        assert client.get("/v1/view").json()["sensors"] == []
        _put(bus_session, KEYS.scan("van/front"), encode_cloud("f", 7, points))
        _seen(client, "van/front")
        _put(bus_session, KEYS.labels("van/front"), encode_labels("f", 7, truth, 5, 42.0))
        entry = wait_until(lambda: _sensor(client, "van/front"), "the labelled scan is not shown")
        assert entry["points"] == 5000 and entry["shown"] == 1000 and entry["source"] == "bus"
        assert entry["counts"] == np.bincount(truth, minlength=5).tolist() and entry["unlabelled"] == 0
        assert (entry["frame"], entry["seq"], entry["model_version"], entry["latency_ms"]) == ("f", 7, 5, 42.0)
        state = client.get("/v1/view").json()
        names = [c["name"] for c in state["classes"]]
        assert names == ["vegetation", "wire", "pole", "ground", "facade"]
        assert [c["colour"] for c in state["classes"]] == class_colours(names)
        assert state["latency"]["scans"] == 1 and state["latency"]["p50_ms"] == 42.0 and state["view_points"] == 1000
        r = client.get("/v1/view/scan", params={"sensor": "van/front"})
        assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
        head, shown, labels = parse_frame(r.content)
        assert head["id"] == entry["id"] and head["counts"] == entry["counts"] and len(shown) == 1000
        # the points drawn are points of the scan (float32, relative to the centre), with their own labels
        centre = np.array(head["centre"])
        at = {tuple(np.round(p, 2)): lab for p, lab in zip(points.astype(np.float32).astype(np.float64), truth)}
        assert all(at[tuple(np.round(p, 2))] == lab for p, lab in zip(shown + centre, labels))
        # every class keeps about its share in the 1000 drawn
        assert np.allclose(np.bincount(labels, minlength=5) / 1000, np.bincount(truth, minlength=5) / 5000, atol=0.04)


def test_only_a_labelled_answer_to_a_scan_seen_is_shown_and_bad_labels_are_counted(bus, bus_session):
    points, truth = street_scene(500, seed=3)
    with _client(bus) as client:
        wait_on_the_bus(bus_session, KEYS)
        client.get("/v1/view")  # someone watches
        _put(bus_session, KEYS.labels("ghost"), encode_labels("g", 1, truth, 1, 1.0))  # no scan seen
        _put(bus_session, KEYS.scan("s"), encode_cloud("s", 1, points))
        _seen(client, "s")
        _put(bus_session, KEYS.labels("s"), encode_labels("s", 1, np.full(500, 255), 0, 1.0, status="no_model"))
        _put(bus_session, KEYS.labels("s"), encode_labels("s", 1, truth[:400], 1, 1.0))  # the wrong length
        _put(bus_session, KEYS.labels("s"), b"\x93not a map")
        _put(bus_session, KEYS.scan("s"), b"\x81\xa3bad\x01")
        counted = [f'stacklsh_messages_rejected_total{{key="{key}",reason="{reason}",role="gateway"}} 1.0'
                   for key, reason in (("view_labels", "shape"), ("view_labels", "schema"), ("view_scan", "unknown_field"))]
        wait_until(lambda: all(line in client.get("/metrics").text for line in counted), "every bad message counted")
        assert client.get("/v1/view").json()["sensors"] == []
        assert client.get("/v1/view/scan", params={"sensor": "ghost"}).status_code == 404
        r = client.get("/v1/view/scan", params={"sensor": ""})
        assert r.status_code == 422 and r.json()["detail"]["reason"] == "invalid_query"
        metrics = client.get("/metrics").text
        assert 'stacklsh_messages_rejected_total{key="http_view",reason="no_sensor",role="gateway"} 1.0' in metrics
        assert 'stacklsh_messages_rejected_total{key="http_view",reason="invalid_query",role="gateway"} 1.0' in metrics


def test_a_pointcloud2_scan_shows_its_finite_points_and_counts_every_label(bus, bus_session):
    xyz, truth = street_scene(300, seed=4)
    xyz = xyz.astype(np.float32)
    xyz[::10] = np.nan
    labels = np.where(np.isfinite(xyz).all(axis=1), truth, 255)
    with _client(bus) as client:
        wait_on_the_bus(bus_session, KEYS)
        client.get("/")  # the page opened
        _put(bus_session, KEYS.scan("lidar"), encode_pointcloud2(ros_header("lidar", 12.5), xyz))
        _seen(client, "lidar")
        _put(bus_session, KEYS.labels("lidar"), encode_labels("lidar", 12_500_000_000, labels, 2, 3.0))
        entry = wait_until(lambda: _sensor(client, "lidar"), "the PointCloud2 scan is not shown")
        assert entry["points"] == 300 and entry["shown"] == 270 and entry["unlabelled"] == 30
        _, shown, drawn = parse_frame(client.get("/v1/view/scan", params={"sensor": "lidar"}).content)
        assert (drawn != 255).all() and np.array_equal(drawn, labels[labels != 255])


def test_the_newest_sensors_are_kept_and_view_off_follows_no_scans(bus, bus_session):
    points, truth = street_scene(200, seed=5)
    with _client(bus, view_sensors=2) as client:
        wait_on_the_bus(bus_session, KEYS)
        client.get("/v1/view")
        for i, sensor in enumerate(("a", "b", "c")):
            _put(bus_session, KEYS.scan(sensor), encode_cloud(sensor, i, points))
            _seen(client, sensor)
            _put(bus_session, KEYS.labels(sensor), encode_labels(sensor, i, truth, 1, 1.0))
            wait_until(lambda sensor=sensor: _sensor(client, sensor), f"sensor {sensor} is not shown")
        assert [s["sensor"] for s in client.get("/v1/view").json()["sensors"]] == ["b", "c"]
    with _client(bus, view=False) as client:
        wait_on_the_bus(bus_session, KEYS)
        client.get("/v1/view")  # someone watches
        _put(bus_session, KEYS.scan("d"), encode_cloud("d", 1, points))
        _put(bus_session, KEYS.labels("d"), encode_labels("d", 1, truth, 1, 1.0))
        # then a marker on a key the gateway follows all the same (its model's parts): the
        # router passes one session's puts on in order, so once the marker is counted the scan
        # and its labels, put before it, have reached the gateway's session too, had it followed them
        _put(bus_session, KEYS.model("shard/0"), b"\xc1 not msgpack")
        marker = 'stacklsh_messages_rejected_total{key="model",reason="not_msgpack",role="gateway"} 1.0'
        wait_until(lambda: marker in client.get("/metrics").text, "the marker behind the scan is not counted")
        state = client.get("/v1/view").json()
        assert state["live"] is False and state["sensors"] == [] and state["latency"]["scans"] == 0
        assert client.app.state.gateway.viewer.pending("d") == 0


def test_scans_cost_nothing_while_no_one_watches(bus, bus_session, monkeypatch):
    """Before the viewer's first request, and WATCHING_S after its last, a scan is not kept
    (its labels still count in the latency); a request of the viewer's starts keeping them."""
    import service.view

    points, truth = street_scene(300, seed=6)
    with _client(bus) as client:
        viewer = client.app.state.gateway.viewer
        wait_on_the_bus(bus_session, KEYS)
        for seq, sensor in enumerate(("unwatched", "watched", "forgotten")):
            if sensor == "watched":
                client.get("/v1/view/scan", params={"sensor": "none"})  # a 404, but someone looks
            if sensor == "forgotten":
                monkeypatch.setattr(service.view, "WATCHING_S", 0.0)
            _put(bus_session, KEYS.scan(sensor), encode_cloud(sensor, seq, points))
            if sensor == "watched":
                _seen(client, sensor)
            # a scan not kept leaves nothing to wait for, but its labels come after it and count
            # in the latency, kept or not (read here, not over HTTP: a request of the viewer's watches)
            _put(bus_session, KEYS.labels(sensor), encode_labels(sensor, seq, truth, 1, 2.0))
            wait_until(lambda seq=seq: viewer.latency()["scans"] == seq + 1, f"the labels of {sensor} are not counted")
        monkeypatch.setattr(service.view, "WATCHING_S", 30.0)
        state = client.get("/v1/view").json()
        assert [s["sensor"] for s in state["sensors"]] == ["watched"] and state["latency"]["scans"] == 3


def test_the_page_is_open_and_the_clouds_need_the_token(bus):
    with _client(bus, api_token=TOKEN) as client:
        page = client.get("/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"] and "/static/viewer.js" in page.text
        assert client.get("/static/vendor/three.min.js").status_code == 200
        assert client.get("/static/vendor/LICENSE.three").text.startswith("The MIT License")
        assert "[The viewer](/)" in client.get("/openapi.json").json()["info"]["description"]  # linked from /docs
        for path in ("/v1/view", "/v1/view/events", "/v1/view/scan?sensor=a"):
            r = client.get(path)
            assert r.status_code == 401 and r.json()["detail"]["reason"] == "unauthorised", path
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert client.get("/v1/view", headers=auth).status_code == 200
        assert client.get("/v1/view/scan?sensor=a", headers=auth).status_code == 404
        # classify is open (not guarded), but showing its cloud on the viewer needs the token
        body = encode_cloud("c", 1, street_scene(100, seed=1)[0])
        r = client.post("/v1/classify?show=mine", content=body, headers={"Content-Type": MSGPACK})
        assert r.status_code == 401
        assert client.post("/v1/classify", content=body, headers={"Content-Type": MSGPACK}).status_code == 503  # open: no model yet
        metrics = client.get("/metrics").text
        assert 'stacklsh_messages_rejected_total{key="http_view",reason="unauthorised",role="gateway"} 3.0' in metrics


def test_classify_shows_its_cloud_and_events_stream_each_change_until_shutdown(bus, bus_session, street_model):
    points, _ = street_scene(3000, seed=8)
    settings = GatewaySettings(connect=bus, prefix=PREFIX, view_points=500)
    with serving_model(bus, PREFIX, street_model), served(settings) as (base, app):
        gateway = app.state.gateway
        wait_until_ready(gateway)
        events, opened, ended = [], threading.Event(), threading.Event()

        def listen():
            with httpx2.stream("GET", f"{base}/v1/view/events", timeout=30) as r:
                assert r.headers["content-type"].startswith("text/event-stream")
                opened.set()
                for line in r.iter_lines():
                    if line.startswith("data: "):
                        events.append(json.loads(line[6:]))
            ended.set()  # the stream's own end, not a connection cut (which raises)

        listener = threading.Thread(target=listen, daemon=True)
        listener.start()
        assert opened.wait(10)
        wait_until(lambda: events, "no first event")
        assert events[0]["sensors"] == []
        raw = {"content": np.ascontiguousarray(points, "<f4").tobytes(), "headers": {"Content-Type": "application/octet-stream"}, "timeout": 60}
        r = httpx2.post(f"{base}/v1/classify?show=not%20a%20name", **raw)
        assert r.status_code == 422 and r.json()["detail"]["reason"] == "invalid_query"
        r = httpx2.post(f"{base}/v1/classify?show=upload&frame=f.ply&seq=3", **raw)
        assert r.status_code == 200, r.text
        labels = np.array(r.json()["labels"])
        entry = wait_until(lambda: next((s for e in events for s in e["sensors"] if s["sensor"] == "upload"), None), "no event of the classified cloud")
        assert entry["source"] == "file" and entry["points"] == 3000 and entry["shown"] == 500 and (entry["frame"], entry["seq"]) == ("f.ply", 3)
        assert entry["counts"] == np.bincount(labels, minlength=5).tolist()  # every point labelled; only the drawing is thinned
    # the open stream did not hold the shutdown (uvicorn's waits for every response to end):
    # the server ended it
    listener.join(10)
    assert not listener.is_alive() and ended.is_set()


def test_the_wheel_carries_every_file_of_the_page():
    """pyproject's package-data globs (as setuptools reads them) cover everything under service/static."""
    import tomllib
    from pathlib import Path

    import service

    root = Path(service.__file__).parent
    globs = tomllib.loads((root.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["service"]
    carried = {p for g in globs for p in root.glob(g) if p.is_file()}
    files = {p for p in (root / "static").rglob("*") if p.is_file() and "__pycache__" not in p.parts}
    assert {"index.html", "viewer.js", "three.min.js", "LICENSE.three", "rebuild.sh"} <= {p.name for p in files}
    assert files == carried
