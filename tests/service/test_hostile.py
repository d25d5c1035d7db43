"""Hostile and careless requests to a gateway labelling with a real model (its parts on a real
Zenoh router on loopback): each refused with a 4xx naming the field, counted, never a 500;
the point budget, tiled labelling, and the header and body deadlines of the served gateway."""

from __future__ import annotations

import functools
import json
import socket
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from gateway_helpers import served, wait_until_ready

from bench.rigs import serving_log, serving_model, wait_until
from service.gateway import create_app
from service.settings import GatewaySettings
from stacklsh.synthetic import street_scene
from worker.messages import encode_cloud

MSGPACK, JSON = "application/msgpack", {"Content-Type": "application/json"}
PREFIX = "hostile"


@pytest.fixture(scope="module")
def fleet_bus(bus, street_model, tmp_path_factory):
    with serving_model(bus, PREFIX, street_model), serving_log(bus, PREFIX, tmp_path_factory.mktemp("log") / "log.sqlite"):
        yield bus


@pytest.fixture
def client(fleet_bus):
    with TestClient(create_app(GatewaySettings(connect=fleet_bus, prefix=PREFIX, tile_points=800))) as c:
        wait_until_ready(c.app.state.gateway)
        yield c


def _refused(r, status: int, reason: str, field: str | None = None) -> dict:
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    assert detail["reason"] == reason, detail
    if field is not None:
        assert field in detail["message"], detail
    return detail


def _rejections(client, key: str, reason: str) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(f'stacklsh_messages_rejected_total{{key="{key}",reason="{reason}",role="gateway"}}'):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


@pytest.mark.parametrize(("labels", "reason"), [([7], "label"), ([5], "label"), ([254], "label"), ([1.7], "schema"), ([2 ** 70], "schema"), ([True], "schema")])
def test_train_refuses_labels_the_fleet_would_drop(client, labels, reason):
    body = json.dumps({"frame": "f", "seq": 1, "points": [[0, 0, 0]], "labels": labels})
    _refused(client.post("/v1/train", content=body, headers=JSON), 400, reason, "labels")
    assert _rejections(client, "http_train", reason) == 1


def test_train_refuses_a_msgpack_label_outside_the_class_table_and_takes_the_table_and_255(client):
    points, labels = street_scene(200, seed=2)
    bad = labels.copy()
    bad[[3, 9]] = 5
    detail = _refused(client.post("/v1/train", content=encode_cloud("f", 1, points, bad), headers={"Content-Type": MSGPACK}), 400, "label")
    assert "2 of them (e.g. 5)" in detail["message"] and "4 facade" in detail["message"]
    labels[::3] = 255
    r = client.post("/v1/train", content=encode_cloud("f", 2, points, labels), headers={"Content-Type": MSGPACK})
    assert r.status_code == 200 and r.json()["accepted"] == int((labels != 255).sum())


def test_numbers_that_do_not_fit_and_deep_nesting_get_4xx_naming_the_field(client):
    raw = {"Content-Type": "application/octet-stream"}
    cloud = np.zeros((3, 3), "<f4").tobytes()
    for query in ("seq=abc", f"seq={2 ** 70}", f"seq={-(2 ** 63) - 1}", "frame="):
        _refused(client.post(f"/v1/classify?{query}", content=cloud, headers=raw), 422, "invalid_query", query.split("=")[0])
    assert client.post(f"/v1/classify?seq={2 ** 64 - 1}", content=cloud, headers={**raw, "Accept": MSGPACK}).status_code == 200
    for deep in ("[" * 100_000 + "]" * 100_000, '{"frame": "f", "seq": 1, "points": ' + "[" * 100_000 + "]" * 100_000 + "}"):
        _refused(client.post("/v1/classify", content=deep, headers=JSON), 400, "too_deep", "JSON")
    _refused(client.post("/v1/train", content=json.dumps({"frame": "f", "seq": 2 ** 70, "points": [[0, 0, 0]], "labels": [1]}), headers=JSON), 400, "schema", "seq")
    assert _rejections(client, "http_classify", "invalid_query") == 4


def test_a_cloud_wider_than_the_models_finest_grid_is_refused_up_front(client, street_model):
    limit = street_model.max_extent
    under = np.array([[0, 0, 0], [0, limit - 1.0, 0]], np.float32)
    over = np.array([[0, 0, 0], [0, limit + 1.0, 0]], np.float32)
    assert client.post("/v1/classify", content=encode_cloud("w", 1, under), headers={"Content-Type": MSGPACK}).status_code == 200
    for path, labels in (("/v1/classify", None), ("/v1/train", [1, 1])):
        _refused(client.post(path, content=encode_cloud("w", 1, over, labels), headers={"Content-Type": MSGPACK}), 400, "extent", "along y")
    with pytest.raises(ValueError, match="voxel"):  # the limit is the model's: just over it, it cannot label the cloud itself
        street_model.decision_function(np.array([[0, 0, 0], [0, limit + 1.0, 0]]))


def test_a_big_cloud_is_labelled_in_tiles_as_the_whole_cloud_is(client, street_model):
    points, _ = street_scene(4000, seed=9, length=120.0)  # tile_points=800: several tiles
    r = client.post("/v1/classify?proba=true", content=encode_cloud("big", 1, points), headers={"Content-Type": MSGPACK, "Accept": "application/json"})
    assert r.status_code == 200, r.text
    whole = street_model.decision_function(points)
    assert np.array_equal(r.json()["labels"], whole.argmax(axis=1))
    assert np.allclose(r.json()["proba"], street_model.proba_from_scores(whole), atol=1e-3)


def test_a_small_cloud_is_labelled_between_the_tiles_of_a_big_one(client, monkeypatch):
    # a big cloud's plan and each of its tiles are jobs of the labelling thread, so a small
    # cloud posted meanwhile is labelled before the big one's next tile, not after its last
    gateway, real = client.app.state.gateway, client.app.state.gateway.label
    done, big, small_queued = [], [], threading.Event()

    def label(work):
        me = threading.get_ident()  # the thread handling one request
        if not big:
            big.append(me)
        if me != big[0]:
            small_queued.set()
        elif done.count(me) == 2:  # the plan and one tile done: the next waits for the small cloud
            assert small_queued.wait(30)
        out = real(work)
        done.append(me)
        return out

    monkeypatch.setattr(gateway, "label", label)
    points, _ = street_scene(4000, seed=9, length=120.0)  # tile_points=800: several tiles
    answers = {}

    def post(name, pts):
        answers[name] = client.post("/v1/classify", content=encode_cloud(name, 1, pts), headers={"Content-Type": MSGPACK})

    worker = threading.Thread(target=post, args=("big", points))
    worker.start()
    deadline = time.monotonic() + 30
    while len(done) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    post("small", points[:300])
    worker.join(60)
    assert answers["big"].status_code == answers["small"].status_code == 200
    small = next(i for i, ident in enumerate(done) if ident != big[0])
    assert 2 <= small < len(done) - 1 and done.count(big[0]) >= 4  # the plan, two tiles or more


def _partial_request(base: str, path: str, body_bytes: int, sent: int) -> socket.socket:
    """A request whose headers are complete and whose body stops after ``sent`` of ``body_bytes`` bytes."""
    host, port = base.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)))
    s.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\nContent-Length: {body_bytes}\r\n\r\n".encode() + b"\0" * sent)
    return s


def test_the_point_budget_is_taken_before_the_body_is_read_and_over_it_429_with_retry_after(fleet_bus):
    import httpx2

    settings = GatewaySettings(connect=fleet_bus, prefix=PREFIX, max_points=1000, max_points_in_flight=1500)
    with served(settings) as (base, app):
        wait_until_ready(app.state.gateway)
        stalled = _partial_request(base, "/v1/classify", 12 * 1000, 12)  # 1,000 points declared, one sent
        try:
            # its points are taken from its Content-Length, before its body is read
            wait_until(lambda: app.state.gateway.budget.held >= 1000, "the stalled request to take its points")
            points = np.zeros((600, 3), "<f4").tobytes()
            r = httpx2.post(f"{base}/v1/classify", content=points, headers={"Content-Type": "application/octet-stream"})
            assert r.status_code == 429 and r.headers["retry-after"] == "1" and r.json()["detail"]["reason"] == "busy", r.text
            assert "max_points_in_flight" in r.json()["detail"]["message"]
            small = np.zeros((400, 3), "<f4").tobytes()
            assert httpx2.post(f"{base}/v1/classify", content=small, headers={"Content-Type": "application/octet-stream"}).status_code == 200
        finally:
            stalled.close()
        deadline = time.monotonic() + 5
        while app.state.gateway.budget.held and time.monotonic() < deadline:
            time.sleep(0.05)
        assert app.state.gateway.budget.held == 0  # the stalled request gave its points back when it went away
        assert httpx2.post(f"{base}/v1/classify", content=points, headers={"Content-Type": "application/octet-stream"}).status_code == 200


def _closed_by_server(s: socket.socket, within: float) -> bytes | None:
    """What the server sent before closing ``s``, or None when it was still open after ``within`` s."""
    s.settimeout(within)
    got = b""
    try:
        while chunk := s.recv(65536):
            got += chunk
    except TimeoutError:
        return None
    return got


def test_stalled_headers_and_bodies_are_closed_by_the_server_within_their_deadlines(fleet_bus):
    settings = GatewaySettings(connect=fleet_bus, prefix=PREFIX, header_timeout_s=1.0, body_timeout_s=1.5)
    with served(settings) as (base, _app):
        host, port = base.removeprefix("http://").split(":")
        silent = [socket.create_connection((host, int(port))) for _ in range(40)]  # nothing sent
        for s in silent[:20]:
            s.sendall(b"POST /v1/classify HTTP/1.1\r\nHost: x\r\nContent-")  # headers never finished
        bodies = [_partial_request(base, "/v1/classify", 12_000, 100) for _ in range(40)]  # a route reading its body
        unread = [_partial_request(base, "/healthz", 12_000, 100) for _ in range(10)]  # a route that never reads it
        results = {}

        def watch(name, s, within):
            results[name] = _closed_by_server(s, within)

        threads = [threading.Thread(target=watch, args=(("silent", i), s, 4.0)) for i, s in enumerate(silent)]
        threads += [threading.Thread(target=watch, args=(("body", i), s, 4.0)) for i, s in enumerate(bodies)]
        threads += [threading.Thread(target=watch, args=(("unread", i), s, 9.0)) for i, s in enumerate(unread)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        try:
            assert all(results[("silent", i)] == b"" for i in range(40)), "a connection without its headers stayed open"
            for i in range(40):
                answer = results[("body", i)]
                assert answer is not None and answer.startswith(b"HTTP/1.1 408"), answer
                assert b'"reason":"body_timeout"' in answer
            assert all(results[("unread", i)] is not None for i in range(10)), "a body nobody reads kept its connection"
        finally:
            for s in silent + bodies + unread:
                s.close()


def test_a_body_whose_route_answers_too_late_gets_the_servers_own_408_and_is_counted():
    # a route that waits on its body with no deadline of its own: what a route's late 408 (a
    # loaded host) leaves to the server's backstop, which must still answer the refusal
    import uvicorn

    from service.server import DeadlineH11Protocol
    from worker.localfleet import free_port

    async def app(scope, receive, send):
        if scope["type"] != "http":
            return
        while (await receive())["type"] == "http.request":
            pass

    refused = []
    port = free_port()
    protocol = functools.partial(DeadlineH11Protocol, header_timeout_s=1.0, body_timeout_s=0.5, on_body_timeout=refused.append)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, http=protocol, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: server.started, "uvicorn to start")
        stalled = _partial_request(f"http://127.0.0.1:{port}", "/v1/classify", 12_000, 100)
        try:
            answer = _closed_by_server(stalled, 10.0)
        finally:
            stalled.close()
        assert answer is not None and answer.startswith(b"HTTP/1.1 408"), answer
        head, _, body = answer.partition(b"\r\n\r\n")
        assert b"connection: close" in head.lower()
        assert json.loads(body)["detail"]["reason"] == "body_timeout"
        assert refused == ["/v1/classify"]
    finally:
        server.should_exit = True
        thread.join(10)
