"""Helpers of the gateway tests: a gateway served by uvicorn on loopback, waiting for its model."""

import threading
import time
from contextlib import contextmanager

from worker.localfleet import free_port


def wait_until_ready(gateway, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while gateway.assembler.model()[0] is None:
        assert time.monotonic() < deadline, "the gateway assembled no model"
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
