"""Helpers of the gateway tests: a gateway served by uvicorn on loopback, waiting for its model
or for its subscriptions to reach the router."""

import threading
import time
from contextlib import contextmanager

from worker.bus import fleet_status
from worker.localfleet import free_port


def wait_until_ready(gateway, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while gateway.assembler.model()[0] is None:
        assert time.monotonic() < deadline, "the gateway assembled no model"
        time.sleep(0.05)


def wait_on_the_bus(session, keys, timeout: float = 10.0) -> None:
    """Wait until a gateway answers ``session``'s query of its status on the bus. It declares
    its status queryable after its subscriptions, and the router takes a session's
    declarations in order: once the query reaches the gateway, so do the puts on the keys it
    subscribes to (not a fixed sleep, which a busy machine outlasts)."""
    deadline = time.monotonic() + timeout
    while not fleet_status(session, keys, timeout=1.0, role="gateway"):
        assert time.monotonic() < deadline, "the gateway does not answer on the bus"
        time.sleep(0.05)


@contextmanager
def served(settings):
    """The gateway of ``settings`` served by uvicorn (with its deadlines) on a free loopback
    port, in a thread: yields ``(base url, app)``."""
    from service.gateway import create_app
    from service.server import http_server

    settings = settings.model_copy(update={"host": "127.0.0.1", "port": free_port()})
    app = create_app(settings)
    server = http_server(app, settings)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{settings.port}", app
    finally:
        server.should_exit = True
        thread.join(10)
