"""``GET /v1/classes`` and ``POST /v1/classes``: the live class table, read and changed while
the fleet runs (the context learner makes the change, :mod:`worker.context`)."""

from __future__ import annotations

import json

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from service.deps import RETRY_AFTER_S, GatewayDep, classes_token
from service.schemas import ClassChangeRequest, ClassTableAnswer, errors, inline_schema
from worker.client import ClassChangeRefused, change_classes

router = APIRouter(prefix="/v1", tags=["classes"])

#: the status of a refusal by its reason
_STATUS = {"bad_change": 400, "too_large": 413, "content_type": 415, "conflict": 409, "no_model": 409, "store": 503, "no_learner": 503}

#: the largest class change body read (a change is a few names and codes)
MAX_CHANGE_BYTES = 64 * 1024


def _refused(gateway, reason: str, message: str) -> HTTPException:
    gateway.stats.reject("http_classes", reason)
    status = _STATUS.get(reason, 400)
    return HTTPException(status, detail={"reason": reason, "message": message}, headers={"Retry-After": str(RETRY_AFTER_S)} if status == 503 else None)


async def _ask(gateway, change: dict | None, encoding: str | None = None) -> dict:
    try:
        return await run_in_threadpool(change_classes, gateway.session, gateway.keys, change, encoding=encoding, timeout=gateway.settings.log_timeout_s)
    except ClassChangeRefused as exc:
        raise _refused(gateway, exc.reason, str(exc)) from None


async def _change_body(request: Request, gateway) -> ClassChangeRequest:
    """The request's class change: JSON of :class:`ClassChangeRequest`, read here (as every
    route reads its body) so that each refusal has the shape of the others."""
    if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
        raise _refused(gateway, "content_type", "a class change is JSON (Content-Type: application/json)")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_CHANGE_BYTES:
            raise _refused(gateway, "too_large", f"a class change is a few names and codes, not over {MAX_CHANGE_BYTES:,} bytes")
    try:
        return ClassChangeRequest.model_validate(json.loads(body))
    except (ValueError, ValidationError) as exc:  # not JSON, not UTF-8, or not a change
        first = exc.errors()[0] if isinstance(exc, ValidationError) else None
        where = " ".join(map(str, first["loc"])) + ": " + first["msg"] if first else str(exc)
        raise _refused(gateway, "bad_change", f"a class change is {{op, name, to?, reads?, writes?, encoding?}}: {where}") from None


@router.get("/classes", summary="The live class table", dependencies=[Depends(classes_token)], response_model=ClassTableAnswer,
            response_model_exclude_unset=True, responses=errors(401, 409, 503))
async def classes(gateway: GatewayDep) -> dict:
    """The table as the fleet's context learner holds it (409 before the fleet has a model, 503
    when no context learner answers)."""
    return await _ask(gateway, None)


@router.post(
    "/classes", summary="Add, split, rename or remove a class while the fleet runs", dependencies=[Depends(classes_token)],
    response_model=ClassTableAnswer, response_model_exclude_unset=True, responses=errors(400, 401, 409, 413, 415, 503),
    openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
        "schema": inline_schema(ClassChangeRequest), "example": {"op": "add", "name": "car", "reads": [10]}}}}},
)
async def change(gateway: GatewayDep, request: Request) -> dict:
    """200 once the change is made and saved: the learners, hashers, training log and this
    gateway take the new table from the bus within a publication or two, and the next labelled
    clouds teach a new class. 400 for a change the table cannot take (a code another class
    reads, a name taken), 409 when ``encoding`` is not the table's any more (read it again),
    503 when no context learner answered or it could not save."""
    body = await _change_body(request, gateway)
    change = body.model_dump(exclude_none=True, exclude={"encoding"})
    if not change.get("reads"):
        change.pop("reads", None)
    return await _ask(gateway, change, body.encoding)
