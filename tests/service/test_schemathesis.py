"""Schemathesis over every operation of the schema the served gateway gives (uvicorn on
loopback, a real model on a real Zenoh router, the token on, classify guarded): no 5xx, and
every answer's status, content type, headers and body as the schema declares them. The
benchmark runs 10,000 of these cases (``python -m bench.fuzz_gateway fuzz``)."""

from __future__ import annotations

from gateway_helpers import served, wait_until_ready

from bench.fuzz_gateway import TOKEN, fuzz
from bench.rigs import serving_context_learner, serving_log, serving_model
from service.settings import GatewaySettings

PREFIX = "fuzz"


def test_every_operation_answers_as_its_schema_says_and_never_5xx(bus, street_model, tmp_path):
    settings = GatewaySettings(connect=bus, prefix=PREFIX, api_token=TOKEN, guard_classify=True, max_points=5000, max_points_in_flight=20_000, tile_points=2000)
    with (serving_model(bus, PREFIX, street_model), serving_log(bus, PREFIX, tmp_path / "log.sqlite"),
          serving_context_learner(bus, PREFIX, street_model, tmp_path / "state"), served(settings) as (base, app)):
        wait_until_ready(app.state.gateway)
        doc = fuzz(base, cases=600)
    assert doc["operations"] == 10 and doc["cases"] >= 300
    assert doc["not_fuzzed"] == ["GET /v1/view/events"]  # an endless stream: tests/service/test_view.py
    assert doc["server_errors"] == 0 and doc["failures"] == [], doc["failures"][:3]
    classify = doc["statuses"]["POST /v1/classify"]
    assert classify.get("200", 0) > 0 and sum(n for code, n in classify.items() if code.startswith("4")) > 0  # labelled some, refused some
    changes = doc["statuses"]["POST /v1/classes"]
    assert changes.get("200", 0) > 0 and changes.get("400", 0) > 0, changes  # made some, refused some
