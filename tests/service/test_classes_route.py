"""``/v1/classes`` on a served gateway with a real context learner: the table read and changed
over HTTP, and every refusal in the shape of the others, counted."""

from __future__ import annotations

import json

import httpx
from gateway_helpers import served, wait_until_ready

from bench.rigs import serving_context_learner, serving_model
from service.settings import GatewaySettings

PREFIX = "classes-route"
TOKEN = "classes-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def test_the_class_table_is_read_and_changed_over_http(bus, street_model, tmp_path):
    settings = GatewaySettings(connect=bus, prefix=PREFIX, api_token=TOKEN)
    with serving_model(bus, PREFIX, street_model), serving_context_learner(bus, PREFIX, street_model, tmp_path) as learner, served(settings) as (base, app):
        wait_until_ready(app.state.gateway)
        assert httpx.get(f"{base}/v1/classes").status_code == 401
        table = httpx.get(f"{base}/v1/classes", headers=AUTH).json()
        assert [c["name"] for c in table["class_table"]["classes"]] == ["vegetation", "wire", "pole", "ground", "facade"]

        def post(body: bytes, content_type="application/json"):
            r = httpx.post(f"{base}/v1/classes", content=body, headers={**AUTH, "Content-Type": content_type})
            return r.status_code, r.json()

        for body, content_type, status, reason in [
            (b'{"op": "add"}', "text/plain", 415, "content_type"),
            (b"x" * 70_000, "application/json", 413, "too_large"),
            (b"\xff\xfe not json", "application/json", 400, "bad_change"),
            (b'{"op": "merge", "name": "car"}', "application/json", 400, "bad_change"),
            (b'{"op": "add", "name": "car", "reads": [6]}', "application/json", 400, "bad_change"),  # facade reads 6
            (json.dumps({"op": "add", "name": "car", "reads": [65], "encoding": "123"}).encode(), "application/json", 409, "conflict"),
        ]:
            got, answer = post(body, content_type)
            assert (got, answer["detail"]["reason"]) == (status, reason), (body[:40], answer)
        got, answer = post(json.dumps({"op": "add", "name": "car", "reads": [65], "encoding": table["encoding"]}).encode())
        assert got == 200 and answer["made"] == "added class 'car' (reads [65])", answer
        assert answer["class_table"]["classes"][-1] == {"name": "car", "reads": [65], "writes": 65}
        assert learner.encoding.n_classes == 6 and f"{learner.encoding.id:x}" == answer["encoding"]
        again = httpx.get(f"{base}/v1/classes", headers=AUTH).json()
        assert again["class_changes"] == [{"op": "add", "name": "car", "reads": [65]}]
        rejected = app.state.gateway.stats.snapshot()["rejected"]
        assert rejected["http_classes:bad_change"] == 3 and rejected["http_classes:conflict"] == 1
