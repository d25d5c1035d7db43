"""The gateway's access control and limits, in process, on a real Zenoh router on loopback."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from bench.rigs import serving_log, wait_until
from service.gateway import create_app
from service.settings import GatewaySettings
from stacklsh.encoding import Encoding
from stacklsh.featureset import FEATURE_REVISIONS
from stacklsh.hashing import ball_masks
from stacklsh.synthetic import street_scene
from worker.bus import Keys, open_session
from worker.messages import decode_cloud, encode_cloud

MSGPACK = "application/msgpack"
TOKEN = "s3cret-token"


@pytest.fixture
def received(bus, tmp_path):
    """Training clouds committed to a training log on the bus, as the hashers get them (key, decoded cloud)."""
    got, lock, probed = [], threading.Lock(), threading.Event()
    probe = Keys("gw").log_entry("probe")
    with serving_log(bus, "gw", tmp_path / "log.sqlite"), open_session(bus) as session:
        def take(sample):
            if str(sample.key_expr) == probe:
                probed.set()
                return
            with lock:
                got.append((str(sample.key_expr), decode_cloud(sample.payload.to_bytes(), require_labels=True)))

        sub = session.declare_subscriber(Keys("gw").log_entry("*"), take)
        # the subscription has reached the router once a put of another session's reaches it
        with open_session(bus) as other:
            deadline = time.monotonic() + 10
            while not probed.wait(0.2):
                assert time.monotonic() < deadline, "the subscription did not reach the router"
                other.put(probe, b"probe")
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
        # the first cloud with the token is the log's first entry: nothing came before it
        r = client.post("/v1/train?sensor=van", content=body, headers={"Content-Type": MSGPACK, "Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200, r.text
        assert r.json() == {"accepted": int((labels != 255).sum()), "points": len(points), "key": "gw/log/append/van", "lsn": 1, "duplicate": False}
        wait_until(lambda: received, "the entry on the bus")
        key, cloud = received[0]
        assert key == "gw/log/entry/1" and np.array_equal(cloud.labels, labels) and np.allclose(cloud.points, points)
        # the same cloud again (a retry): acknowledged, not logged twice; the next cloud is entry 2
        r = client.post("/v1/train?sensor=van", content=body, headers={"Content-Type": MSGPACK, "Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200 and r.json()["lsn"] == 1 and r.json()["duplicate"] is True
        other = encode_cloud("tile", 2, points, labels)
        r = client.post("/v1/train?sensor=van", content=other, headers={"Content-Type": MSGPACK, "Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200 and r.json()["lsn"] == 2 and r.json()["duplicate"] is False
        wait_until(lambda: any(key == "gw/log/entry/2" for key, _ in received), "the next entry on the bus")
        # (entry 1 may go out again: the log redelivers what no learner took, after 5 s)
        assert {key for key, _ in received} == {"gw/log/entry/1", "gw/log/entry/2"}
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


def test_train_without_a_training_log_is_not_acknowledged(bus):
    _, _, body = _labelled()
    with _client(bus, log_timeout_s=0.5) as client:
        r = client.post("/v1/train", content=body, headers={"Content-Type": MSGPACK})
    assert r.status_code == 503 and r.json()["detail"]["reason"] == "no_log" and r.headers["retry-after"] == "1"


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


#: the routes anyone may call; every other route must depend on the bearer token (the viewer's page
#: holds no data: its clouds come from /v1/view/*, which do)
OPEN_ROUTES = {"/healthz", "/readyz", "/metrics", "/v1/model", "/"}


def _api_routes(app) -> list:
    """The app's FastAPI routes, through included routers (``iter_route_contexts`` where FastAPI has it)."""
    from fastapi import routing

    walk = getattr(routing, "iter_route_contexts", None)
    return [r for r in (walk(app.routes) if walk else app.routes) if hasattr(r, "dependant")]


def _depends_on(dependant, call) -> bool:
    return any(d.call is call or _depends_on(d, call) for d in dependant.dependencies)


def test_every_route_but_the_open_ones_refuses_a_request_without_the_token(bus):
    from service.deps import bearer

    _, _, body = _labelled()
    with _client(bus, api_token=TOKEN, guard_classify=True) as client:
        routes = _api_routes(client.app)
        assert {r.path for r in routes} >= OPEN_ROUTES
        guarded = [r for r in routes if r.path not in OPEN_ROUTES]
        assert {r.path for r in guarded} >= {"/v1/classify", "/v1/train", "/v1/view", "/v1/view/events", "/v1/view/scan"}
        for route in guarded:
            assert _depends_on(route.dependant, bearer), f"{route.path} does not depend on the bearer token"
            for method in route.methods:
                r = client.request(method, route.path, content=body, headers={"Content-Type": MSGPACK})
                assert r.status_code == 401, (method, route.path, r.text)
                assert r.json()["detail"]["reason"] == "unauthorised" and r.headers["www-authenticate"] == "Bearer"
                r = client.request(method, route.path, content=body, headers={"Content-Type": MSGPACK, "Authorization": "Basic " + TOKEN})
                assert r.status_code == 401, (method, route.path, r.text)
        metrics = client.get("/metrics").text
        assert 'stacklsh_messages_rejected_total{key="http_classify",reason="unauthorised",role="gateway"} 2.0' in metrics


class _StubModel:
    """Scores that favour class 4 for every point: enough of a model for the routes."""

    slot_of_code_ = np.array([0, 1, 2, 0])
    points_learned_ = 1234
    stacked = serves_stacked = True

    def classes_table(self):
        return None  # Oakland's

    def decision_function(self, points, timings=None):
        if np.ptp(points, axis=0).max() > 1e5:
            raise ValueError("cloud too large for its voxel edge (over 2**20 voxels along an axis)")
        scores = np.zeros((len(points), 5))
        scores[:, 4] = 1.0
        if timings is not None:
            timings["hash"] = 0.001
        return scores

    def proba_from_scores(self, scores):
        e = np.exp(scores)
        return e / e.sum(axis=1, keepdims=True)


#: the stub model's encoding: what the gateway reads of one, with arrays of one feature
STUB_ENCODING = Encoding(
    params={"bits": 4, "hamming_radius": 1, "folds": 5, "features": "paper"}, n_classes=5, n_point_features=1,
    feature_revision=FEATURE_REVISIONS["paper"], feature_mean=np.zeros(1), feature_scale=np.ones(1, np.float32),
    hyperplanes=np.ones((4, 1), np.float32), masks=ball_masks(4, 1),
)


def _with_stub_model(client, monkeypatch):
    assembler = client.app.state.gateway.assembler
    assembler.encoding = STUB_ENCODING
    assembler._shards[STUB_ENCODING.id] = {0: {"version": 3, "stamp": time.time() - 2.0}}
    monkeypatch.setattr(assembler, "model", lambda: (_StubModel(), 3))
    return assembler


def test_get_model_validates_against_its_model_with_and_without_a_model(bus, monkeypatch):
    from service.schemas import ModelInfo

    with _client(bus) as client:
        r = client.get("/v1/model")
        assert r.status_code == 200
        before = ModelInfo.model_validate(r.json())
        assert before.ready is False and before.encoding is None and "bits" not in r.json()
        assert set(r.json()) == set(client.app.state.gateway.assembler.info()) | {"classes", "class_table", "workers"}
        assert before.workers[f"gateway/{client.app.state.gateway.settings.host}:{client.app.state.gateway.settings.port}"].role == "gateway"  # itself, on the bus
        assert before.class_table.classes[2].name == "pole" and before.class_table.classes[2].writes == 64  # Oakland's before any encoding
        assembler = _with_stub_model(client, monkeypatch)
        r = client.get("/v1/model")
        doc = r.json()
        info = ModelInfo.model_validate(doc)
        assert set(doc) == set(assembler.info()) | {"classes", "class_table", "workers"}  # nothing the assembler reports is dropped
        assert info.ready and info.version == 3 and info.bits == 4 and info.encoding == f"{STUB_ENCODING.id:x}" and info.codes_populated == 2
        assert info.parts["shard/0"].version == 3 and info.classes[0] == "vegetation"
        assert client.get("/readyz").json() == {"ready": True, "model_version": 3}


def test_classify_answers_validate_against_the_result_model(bus, monkeypatch):
    from service.schemas import ClassifyResult
    from worker.messages import decode_labels

    points, _ = street_scene(200, seed=8)
    with _client(bus) as client:
        r = client.get("/readyz")
        assert r.status_code == 503 and r.json() == {"ready": False, "reason": "no model assembled yet"}
        _with_stub_model(client, monkeypatch)
        r = client.post("/v1/classify", content=encode_cloud("s", 5, points), headers={"Content-Type": MSGPACK})
        assert r.status_code == 200, r.text
        result = ClassifyResult.model_validate(r.json())
        assert "proba" not in r.json() and result.frame == "s" and result.seq == 5 and result.model_version == 3
        assert result.labels == [4] * len(points)
        r = client.post("/v1/classify?proba=true&frame=raw&seq=9", content=points.astype("<f4").tobytes(), headers={"Content-Type": "application/octet-stream"})
        result = ClassifyResult.model_validate(r.json())
        assert result.frame == "raw" and result.seq == 9 and len(result.proba) == len(points) and len(result.proba[0]) == 5
        r = client.post("/v1/classify", content=encode_cloud("s", 6, points), headers={"Content-Type": MSGPACK, "Accept": MSGPACK})
        assert r.headers["content-type"] == MSGPACK
        doc = decode_labels(r.content)
        ClassifyResult.model_validate({**doc, "labels": doc["labels"].tolist()})
        r = client.post("/v1/classify?seq=nine", content=points.astype("<f4").tobytes(), headers={"Content-Type": "application/octet-stream"})
        assert r.status_code == 422


@pytest.mark.parametrize("doc", [
    {"frame": "j", "seq": 1, "points": [[1, 2, 2 ** 1100]]},  # an int no float holds
    {"frame": "j", "seq": 1, "points": [[1, 2, 3]], "labels": [2 ** 70]},
    {"frame": "j", "seq": 2 ** 70, "points": [[1, 2, 3]], "labels": [1]},  # no msgpack int holds it
    {"frame": "\ud800", "seq": 1, "points": [[1, 2, 3]], "labels": [1]},  # a lone surrogate: not UTF-8
])
def test_json_that_msgpack_cannot_carry_gets_400_on_both_routes(bus, doc):
    import json

    with _client(bus) as client:
        for path in ("/v1/train", "/v1/classify"):
            r = client.post(path, content=json.dumps(doc).encode(), headers={"Content-Type": "application/json"})
            assert r.status_code == 400 and r.json()["detail"]["reason"] == "schema", (path, r.text)


def test_shapes_numpy_cannot_make_get_400_not_500(bus):
    import msgpack

    with _client(bus) as client:
        for shape in ([2 ** 63, 0], [0, 2 ** 62]):
            body = msgpack.packb({"frame": "x", "seq": 1, "points": {"dtype": "<f4", "shape": shape, "data": b""}})
            r = client.post("/v1/classify", content=body, headers={"Content-Type": MSGPACK})
            assert r.status_code == 400 and r.json()["detail"]["reason"] == "shape", r.text


def test_a_cloud_the_model_cannot_take_gets_400_and_is_counted(bus, monkeypatch):
    wider_than_any_grid = np.array([[0, 0, 0], [3e6, 0, 0]], np.float32)
    wider_than_the_stub_takes = np.array([[0, 0, 0], [1.2e5, 0, 0]], np.float32)  # within the paper features' 262 km
    with _client(bus) as client:
        _with_stub_model(client, monkeypatch)
        r = client.post("/v1/classify", content=encode_cloud("wide", 1, wider_than_any_grid), headers={"Content-Type": MSGPACK})
        assert r.status_code == 400 and r.json()["detail"]["reason"] == "extent" and "262,144 m" in r.json()["detail"]["message"]
        r = client.post("/v1/classify", content=encode_cloud("wide", 2, wider_than_the_stub_takes), headers={"Content-Type": MSGPACK})
        assert r.status_code == 400 and r.json()["detail"]["reason"] == "bad_cloud" and "voxel" in r.json()["detail"]["message"]
        assert client.get("/healthz").status_code == 200
        metrics = client.get("/metrics").text
        for reason in ("extent", "bad_cloud"):
            assert f'stacklsh_messages_rejected_total{{key="http_classify",reason="{reason}",role="gateway"}} 1.0' in metrics


def test_the_model_shows_the_table_the_fleet_was_started_with_until_its_encoding_says():
    from service.routes.model import class_table
    from stacklsh.classes import OAKLAND_TABLE, ClassTable

    seven = ClassTable.from_codes([2, 3, 4, 5, 6, 14, 64]).to_doc()
    assert class_table({}, seven) == seven  # no encoding yet
    assert class_table({}) == OAKLAND_TABLE.to_doc()
    assert class_table({"n_classes": 7, "class_table": seven}, None) == seven  # the encoding's
    assert class_table({"n_classes": 5}, seven) == OAKLAND_TABLE.to_doc()  # an encoding without a table: Oakland's five
