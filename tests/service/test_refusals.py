"""Refusals a client can read: a request refused from its headers (401 without the token, 413
from its Content-Length, 415 from its Content-Type, 429 over the point budget) while its
body of 1 MB or 50 MB is still being sent reaches urllib, requests, httpx and curl as that
status, not as a reset or a broken pipe (the served gateway's lingering close, on a real
uvicorn on loopback)."""

from __future__ import annotations

import shutil
import socket
import subprocess
import urllib.error
import urllib.request

import pytest
from gateway_helpers import served

from bench.rigs import wait_until
from service.settings import GatewaySettings

PREFIX = "refusals"
TOKEN = "secret-token"
MB = 1 << 20
RAW = "application/octet-stream"


def _urllib(url: str, body: bytes, content_type: str) -> tuple[int, dict]:
    request = urllib.request.Request(url, data=body, headers={"Content-Type": content_type}, method="POST")  # urllib asks Connection: close
    try:
        with urllib.request.urlopen(request, timeout=60) as r:
            return r.status, dict(r.headers)
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers)


def _requests(url: str, body: bytes, content_type: str) -> tuple[int, dict]:
    import requests

    r = requests.post(url, data=body, headers={"Content-Type": content_type}, timeout=60)
    return r.status_code, dict(r.headers)


def _httpx(url: str, body: bytes, content_type: str) -> tuple[int, dict]:
    import httpx

    r = httpx.post(url, content=body, headers={"Content-Type": content_type}, timeout=60)
    return r.status_code, dict(r.headers)


def _curl(url: str, body: bytes, content_type: str, tmp_path) -> tuple[int, dict]:
    if shutil.which("curl") is None:
        pytest.skip("no curl here (tests/system-packages.sh installs Debian's)")
    path = tmp_path / "body.bin"
    path.write_bytes(body)
    # "Expect:" off: curl then sends the body at once, as the other clients do, instead of
    # waiting for a 100 Continue that a refusal from the headers never sends
    done = subprocess.run(["curl", "-sS", "-o", "/dev/null", "-D", "-", "-w", "\n%{http_code}", "--max-time", "60", "-H", "Expect:",
                           "-H", f"Content-Type: {content_type}", "--data-binary", f"@{path}", url], capture_output=True, text=True, check=False)
    assert done.returncode == 0, f"curl failed ({done.returncode}): {done.stderr.strip()}"
    *head, code = done.stdout.strip().splitlines()
    headers = dict(line.split(": ", 1) for line in head[1:] if ": " in line)
    return int(code), headers


CLIENTS = {"urllib": _urllib, "requests": _requests, "httpx": _httpx, "curl": _curl}


@pytest.fixture(scope="module")
def gateways(bus):
    """A gateway with a token and a 256 KiB body limit, and one whose point budget a stalled
    request holds (1,000 of 1,500 points: any other body of 12 kB or more gets 429)."""
    guarded = GatewaySettings(connect=bus, prefix=PREFIX, api_token=TOKEN, max_body_bytes=256 << 10)
    budget = GatewaySettings(connect=bus, prefix=PREFIX, max_points=1000, max_points_in_flight=1500, body_timeout_s=600)
    with served(guarded) as (guarded_url, _), served(budget) as (budget_url, app):
        host, port = budget_url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port))) as stalled:  # 1,000 points declared, none sent
            stalled.sendall(f"POST /v1/classify HTTP/1.1\r\nHost: x\r\nContent-Type: {RAW}\r\nContent-Length: 12000\r\n\r\n".encode())
            wait_until(lambda: app.state.gateway.budget.held >= 1000, "the stalled request to take its points")
            yield {"guarded": guarded_url, "budget": budget_url}


#: (gateway, path, content type, status, the header the refusal must carry)
REFUSALS = {
    "401": ("guarded", "/v1/train", "application/msgpack", 401, "www-authenticate"),
    "413": ("guarded", "/v1/classify", RAW, 413, None),
    "415": ("guarded", "/v1/classify", "text/plain", 415, None),
    "429": ("budget", "/v1/classify", RAW, 429, "retry-after"),
}


@pytest.mark.parametrize("size_mb", [1, 50])
@pytest.mark.parametrize("client", list(CLIENTS))
@pytest.mark.parametrize("refusal", list(REFUSALS))
def test_a_refusal_from_the_headers_reaches_a_client_still_sending_its_body(gateways, client, refusal, size_mb, tmp_path):
    gateway, path, content_type, status, header = REFUSALS[refusal]
    body = bytes(size_mb * MB)
    send = CLIENTS[client]
    args = (tmp_path,) if client == "curl" else ()
    got, headers = send(gateways[gateway] + path, body, content_type, *args)
    assert got == status, f"{client} read {got}, not {status}"
    if header is not None:
        assert header in {k.lower() for k in headers}, headers


def test_a_body_past_the_linger_bound_is_cut_off(bus):
    # lingering is bounded: past linger_bytes of a refused body the connection closes, and a
    # client still sending sees it closed, not an answer (the bound is what keeps it cheap)
    settings = GatewaySettings(connect=bus, prefix=PREFIX, api_token=TOKEN, linger_bytes=1 * MB)
    with served(settings) as (url, _):
        assert _urllib(url + "/v1/train", bytes(MB // 2), "application/msgpack")[0] == 401
        with pytest.raises(OSError):
            _urllib(url + "/v1/train", bytes(50 * MB), "application/msgpack")
