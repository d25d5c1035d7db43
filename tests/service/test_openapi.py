"""The gateway's OpenAPI schema: response models, error answers and request bodies."""

from __future__ import annotations

import pytest

from service.gateway import create_app
from service.settings import GatewaySettings

MSGPACK = "application/msgpack"
FILES = {"application/vnd.las", "application/vnd.laszip", "application/x-ply", "application/x-pcd"}


@pytest.fixture(scope="module")
def schema():
    return create_app(GatewaySettings(api_token="t")).openapi()


def _ref(response: dict, media="application/json") -> str:
    return response["content"][media]["schema"]["$ref"].rsplit("/", 1)[-1]


@pytest.mark.parametrize(("path", "model", "codes", "media"), [
    ("/v1/classify", "ClassifyResult", (400, 401, 408, 413, 415, 422, 429, 503), {MSGPACK, "application/json", "application/octet-stream", *FILES}),
    ("/v1/train", "TrainAccepted", (400, 401, 408, 413, 415, 422, 429, 503), {MSGPACK, "application/json"}),
])
def test_the_schema_declares_answers_errors_and_bodies(schema, path, model, codes, media):
    op = schema["paths"][path]["post"]
    assert _ref(op["responses"]["200"]) == model
    for code in codes:
        assert _ref(op["responses"][str(code)]) == "ErrorAnswer", code
    assert op["security"] == [{"HTTPBearer": []}]
    body = op["requestBody"]
    assert body["required"] and set(body["content"]) == media
    cloud = body["content"]["application/json"]["schema"]
    assert {"frame", "seq", "points"} <= set(cloud["required"]) and "$ref" not in str(cloud)
    assert ("labels" in cloud["required"]) == (path == "/v1/train")
    assert "Retry-After" in op["responses"]["429"]["headers"] and "WWW-Authenticate" in op["responses"]["401"]["headers"]
    assert "HTTPValidationError" not in str(op)  # query errors answer as every refusal does


def test_classify_answers_a_file_body_with_the_same_kind_of_file(schema):
    op = schema["paths"]["/v1/classify"]["post"]
    answers = op["responses"]["200"]["content"]
    assert FILES <= set(answers) and FILES <= set(op["requestBody"]["content"])
    for media in FILES:
        assert answers[media]["schema"]["format"] == "binary"
    assert "bad_file" in schema["components"]["schemas"]["Problem"]["properties"]["reason"]["description"]


def test_the_error_shape_is_a_component(schema):
    error = schema["components"]["schemas"]["ErrorAnswer"]
    assert error["required"] == ["detail"]
    problem = schema["components"]["schemas"]["Problem"]
    assert set(problem["required"]) == {"reason", "message"}


@pytest.mark.parametrize(("path", "model"), [("/v1/model", "ModelInfo"), ("/healthz", "Health"), ("/readyz", "Ready")])
def test_every_json_get_has_a_response_model(schema, path, model):
    assert _ref(schema["paths"][path]["get"]["responses"]["200"]) == model


def test_readyz_declares_its_503(schema):
    assert _ref(schema["paths"]["/readyz"]["get"]["responses"]["503"]) == "NotReady"


def test_the_viewer_routes_declare_their_answers(schema):
    paths = schema["paths"]
    assert "/" not in paths  # the page itself is not an API operation; /docs links to it
    view = paths["/v1/view"]["get"]["responses"]
    assert _ref(view["200"]) == "ViewState" and _ref(view["401"]) == "ErrorAnswer"
    events = paths["/v1/view/events"]["get"]["responses"]
    assert set(events["200"]["content"]) == {"text/event-stream"} and _ref(events["401"]) == "ErrorAnswer"
    scan = paths["/v1/view/scan"]["get"]
    assert scan["responses"]["200"]["content"]["application/octet-stream"]["schema"]["format"] == "binary"
    assert {code: _ref(scan["responses"][code]) for code in ("401", "404", "422")} == dict.fromkeys(("401", "404", "422"), "ErrorAnswer")
    assert [p["name"] for p in scan["parameters"]] == ["sensor"] and scan["parameters"][0]["required"]
    for path in ("/v1/view", "/v1/view/events", "/v1/view/scan"):
        assert paths[path]["get"]["security"] == [{"HTTPBearer": []}], path
    show = next(p for p in paths["/v1/classify"]["post"]["parameters"] if p["name"] == "show")
    assert show["schema"]["anyOf"][0]["pattern"] and not show["required"]
