"""Hostile input against a served gateway: schemathesis over every operation, and big
classify requests at once with the gateway's memory sampled.

``python -m bench.fuzz_gateway fuzz --cases 10000 --out fuzz.json`` serves a gateway
(``stacklsh gateway`` in a child process: uvicorn on loopback) with a real model on a real
Zenoh router, the token on and classify guarded, and runs schemathesis cases (positive and
negative) spread over every operation of the schema it serves; every answer is checked: no
5xx, status code, content type, headers and body as the schema declares them.

``python -m bench.fuzz_gateway memory --requests 3 --points 2000000 --out memory.json``
sends that many classify requests of that many points at once (raw float32 bodies of a
synthetic street) and samples the gateway's resident memory from /proc: before, at its
peak, and after the requests; the answers' statuses say which were taken and which refused
(429 with Retry-After). Both print their figures and write them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import msgpack
import schemathesis
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from bench.rigs import rss_bytes, serving_context_learner, serving_log, serving_model
from service.schemas import FILES, MSGPACK
from worker.localfleet import free_port

#: what every answer passes
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance, response_schema_conformance]
TOKEN = "fuzz-token"


def _bytes_of(value):
    return value.data if hasattr(value, "data") and not isinstance(value, dict) else value


@schemathesis.serializer(MSGPACK)
def _msgpack_body(ctx, value):
    try:
        return {"data": msgpack.packb(value, default=_bytes_of, use_bin_type=True)}
    except (OverflowError, TypeError, ValueError):  # an int msgpack has no room for: sent as text, which is not msgpack either
        return {"data": repr(value).encode()}


schemathesis.serializer.alias(list(FILES), "application/octet-stream")


def _endless(op) -> bool:
    """Whether an operation answers with an endless stream (server-sent events): no case of it
    would end, so it is not fuzzed (tests/service/test_view.py checks it)."""
    return "text/event-stream" in op.definition.raw.get("responses", {}).get("200", {}).get("content", {})


def fuzz(base_url: str, *, cases: int, token: str = TOKEN, seed: int = 0) -> dict:
    """``cases`` schemathesis cases spread over every operation of ``base_url``'s schema,
    half of each operation's positive, half negative; every answer checked (:data:`CHECKS`).
    Returns the counts by operation and status, and every failure."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hypothesis_seed
    from hypothesis.errors import Unsatisfiable
    from schemathesis import GenerationMode

    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json")
    every = [result.ok() for result in schema.get_all_operations()]
    operations = [op for op in every if not _endless(op)]
    with_input = [op for op in operations if op.body or op.query]  # the others have one case: their only request
    per_mode = max(1, (cases - len(operations) + len(with_input)) // (2 * max(1, len(with_input))))
    statuses: dict[str, dict[str, int]] = {}
    failures: list[dict] = []
    started = time.perf_counter()
    for op in operations:
        label = f"{op.method.upper()} {op.path}"
        counts = statuses.setdefault(label, {})
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

            @hypothesis_seed(seed)
            @settings(max_examples=per_mode, deadline=None, suppress_health_check=list(HealthCheck), database=None,
                      phases=[Phase.explicit, Phase.generate])
            @given(case=op.as_strategy(generation_mode=mode))
            def run(case):
                response = case.call(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=60)
                counts[str(response.status_code)] = counts.get(str(response.status_code), 0) + 1
                try:
                    case.validate_response(response, checks=CHECKS)
                except Exception as exc:  # noqa: BLE001 - a failed check, kept with its case and the run goes on
                    failures.append({"operation": label, "mode": mode.value, "status": response.status_code,
                                     "failure": f"{type(exc).__name__}: {exc}"[:2000], "curl": case.as_curl_command()[:2000]})

            try:
                run()
            except Unsatisfiable:  # no negative case of an operation without parameters or a body
                pass
    ran = sum(sum(c.values()) for c in statuses.values())
    server_errors = sum(n for c in statuses.values() for code, n in c.items() if code.startswith("5"))
    return {"cases": ran, "operations": len(operations), "not_fuzzed": [f"{op.method.upper()} {op.path}" for op in every if _endless(op)],
            "server_errors": server_errors, "failures": failures,
            "statuses": statuses, "seconds": time.perf_counter() - started}


# -- a served gateway ---------------------------------------------------------------------------
@contextmanager
def served_gateway(model, *, gateway_args: tuple[str, ...] = (), token: str = TOKEN, timeout: float = 120):
    """A Zenoh router here, ``model``'s parts on it, a training log (the gateway acknowledges
    a training cloud once the log holds it), and ``stacklsh gateway`` in a child process on a
    loopback port: yields ``(base url, pid)``."""
    import tempfile

    import httpx2

    from worker.bus import open_router

    endpoint, http = f"tcp/127.0.0.1:{free_port()}", free_port()
    env = {**os.environ, "STACKLSH_API_TOKEN": token, "STACKLSH_LOG_LEVEL": "WARNING"}
    argv = [sys.executable, "-m", "cli.main", "gateway", "--http", f"127.0.0.1:{http}", "--connect", endpoint, "--prefix", "fuzz", *gateway_args]
    with (tempfile.TemporaryDirectory(prefix="stacklsh-fuzz-") as tmp, open_router([endpoint]),
          serving_model(endpoint, "fuzz", model), serving_log(endpoint, "fuzz", Path(tmp) / "log.sqlite"),
          serving_context_learner(endpoint, "fuzz", model, Path(tmp) / "state")):
        child = subprocess.Popen(argv, env=env)
        base = f"http://127.0.0.1:{http}"
        try:
            deadline = time.monotonic() + timeout
            while True:
                try:
                    if httpx2.get(f"{base}/readyz", timeout=2).status_code == 200:
                        break
                except httpx2.HTTPError:
                    pass
                if child.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("the gateway did not come up with a model")
                time.sleep(0.25)
            yield base, child.pid
        finally:
            child.terminate()
            child.wait(30)


def _street_model(points: int, features: str, bits: int):
    from stacklsh.model import StackedLSHClassifier
    from stacklsh.synthetic import street_scene

    return StackedLSHClassifier(bits=bits, folds=3, features=features).fit(*street_scene(points, seed=1))


def memory(base_url: str, pid: int, *, requests: int, points: int, token: str = TOKEN, settle_s: float = 3.0) -> dict:
    """``requests`` classify requests of ``points`` points at once, the gateway's RSS sampled
    every 20 ms: before, peak, and ``settle_s`` after the last answer."""
    import httpx2
    import numpy as np

    from stacklsh.synthetic import street_scene

    cloud, _ = street_scene(points, seed=5, length=max(40.0, points / 2000.0))  # about 100 points a square metre
    body = np.ascontiguousarray(cloud, "<f4").tobytes()
    before = rss_bytes(pid)
    peak, sampling = [before], threading.Event()

    def sample():
        while not sampling.is_set():
            peak[0] = max(peak[0], rss_bytes(pid))
            time.sleep(0.02)

    answers = [None] * requests

    def send(i):
        t = time.perf_counter()
        r = httpx2.post(f"{base_url}/v1/classify", content=body, timeout=600,
                        headers={"Content-Type": "application/octet-stream", "Accept": MSGPACK, "Authorization": f"Bearer {token}"})
        answers[i] = {"status": r.status_code, "seconds": time.perf_counter() - t, "retry_after": r.headers.get("retry-after"),
                      "reason": r.json()["detail"]["reason"] if r.status_code >= 400 else None}

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    senders = [threading.Thread(target=send, args=(i,)) for i in range(requests)]
    started = time.perf_counter()
    for s in senders:
        s.start()
    for s in senders:
        s.join()
    seconds = time.perf_counter() - started
    time.sleep(settle_s)
    sampling.set()
    sampler.join()
    return {"requests": requests, "points": points, "body_bytes": len(body), "answers": answers, "seconds": seconds,
            "rss_before_bytes": before, "rss_peak_bytes": peak[0], "rss_after_bytes": rss_bytes(pid)}


def _mib(n: int) -> str:
    return f"{n / 2**20:,.0f} MiB"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.fuzz_gateway", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    f = sub.add_parser("fuzz", help="schemathesis over every operation")
    f.add_argument("--cases", type=int, default=10_000)
    f.add_argument("--seed", type=int, default=0)
    m = sub.add_parser("memory", help="big classify requests at once, the gateway's memory sampled")
    m.add_argument("--requests", type=int, default=3)
    m.add_argument("--points", type=int, default=2_000_000)
    m.add_argument("--rounds", type=int, default=2, help="rounds of requests, one after another (memory must come back each time)")
    for p in (f, m):
        p.add_argument("--gateway-arg", action="append", default=[], help="a flag for `stacklsh gateway`, repeatable (e.g. --gateway-arg=--tile-points=3000000)")
        p.add_argument("--out", help="write the figures as JSON here")
    args = parser.parse_args(argv)

    if args.mode == "fuzz":
        model = _street_model(3000, "paper", 4)
        gateway_args = ("--guard-classify", *args.gateway_arg)
        with served_gateway(model, gateway_args=gateway_args) as (base, _pid):
            doc = fuzz(base, cases=args.cases, seed=args.seed)
        print(f"{doc['cases']:,} cases over {doc['operations']} operations in {doc['seconds']:.0f} s: "
              f"{doc['server_errors']} 5xx, {len(doc['failures'])} answers outside the schema")
        for op, counts in doc["statuses"].items():
            print(f"  {op}: " + ", ".join(f"{code} x{n}" for code, n in sorted(counts.items())))
        for failure in doc["failures"][:10]:
            print(f"  FAILED {failure['operation']} ({failure['mode']}, {failure['status']}): {failure['failure'][:300]}")
    else:
        model = _street_model(20_000, "compact", 8)  # the fleet's default features and bits
        with served_gateway(model, gateway_args=("--guard-classify", *args.gateway_arg)) as (base, pid):
            rounds = [memory(base, pid, requests=args.requests, points=args.points) for _ in range(args.rounds)]
        doc = {"gateway_args": args.gateway_arg, "rounds": rounds}
        for i, r in enumerate(rounds):
            taken = ", ".join(f"{a['status']}{' ' + a['reason'] if a['reason'] else ''} ({a['seconds']:.1f} s)" for a in r["answers"])
            print(f"round {i + 1}: {r['requests']} x {r['points']:,} points: {taken}; RSS before {_mib(r['rss_before_bytes'])}, "
                  f"peak {_mib(r['rss_peak_bytes'])}, after {_mib(r['rss_after_bytes'])}")
    if args.out:
        Path(args.out).write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
