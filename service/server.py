"""The gateway's HTTP server: uvicorn with deadlines for a request's headers and its body.

uvicorn closes idle keep-alive connections but gives a client that sends its headers (or its
body) a byte at a time all the time it likes, so a few hundred stalled connections hold the
gateway's sockets and memory. :class:`DeadlineH11Protocol` closes a connection whose request
headers have not all arrived ``header_timeout_s`` after the request's first byte (or after
the connection opened), and one whose body has not ended ``body_timeout_s`` after its
headers. A route that reads its body answers 408 itself first (:func:`service.bodies.read_body`
has the same deadline, from a moment later); the protocol's deadline is the backstop for the
rest.
"""

from __future__ import annotations

import asyncio
import functools

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import GatewaySettings

#: seconds a route that reads its body has to answer its 408 before the protocol closes the connection
_BACKSTOP_GRACE_S = 1.0


class DeadlineH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header deadline and a body deadline per request."""

    def __init__(self, *args, header_timeout_s: float, body_timeout_s: float, **kwargs):
        super().__init__(*args, **kwargs)
        self.header_timeout_s, self.body_timeout_s = header_timeout_s, body_timeout_s
        self._deadline: asyncio.TimerHandle | None = None
        self._waiting_for: str | None = None  # "headers" or "body", while a deadline runs

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._arm("headers", self.header_timeout_s)

    def connection_lost(self, exc) -> None:
        self._disarm()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._waiting_for is None and self.conn.their_state is h11.IDLE:
            self._arm("headers", self.header_timeout_s)  # the first bytes of a next request on a kept-alive connection
        super().data_received(data)
        self._follow()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._follow()

    def _follow(self) -> None:
        """Move the deadline on with the client's side of the request: headers, body, done."""
        state = self.conn.their_state
        if state is h11.SEND_BODY and self._waiting_for != "body":
            self._arm("body", self.body_timeout_s + _BACKSTOP_GRACE_S)
        elif state is not h11.IDLE and state is not h11.SEND_BODY:
            self._disarm()
        elif state is h11.IDLE and self._waiting_for == "body":
            self._disarm()  # the request ended and the next has not begun: keep-alive's timeout holds

    def _arm(self, waiting_for: str, seconds: float) -> None:
        self._disarm()
        self._waiting_for = waiting_for
        self._deadline = self.loop.call_later(seconds, self._expired)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
        self._deadline = self._waiting_for = None

    def _expired(self) -> None:
        what = self._waiting_for
        self._deadline = self._waiting_for = None
        if not self.transport.is_closing():
            self.logger.info("closed a connection from %s: its request %s did not arrive in time", self.client, what)
            self.transport.close()


class GatewayServer(uvicorn.Server):
    """uvicorn's server, which first tells the app's endless streams (``GET /v1/view/events``)
    to end as it shuts down: its graceful shutdown waits for every response to finish."""

    def __init__(self, config: uvicorn.Config, stopping):
        super().__init__(config)
        self.stopping = stopping

    async def shutdown(self, sockets=None) -> None:
        self.stopping.set()
        await super().shutdown(sockets)


def http_server(app, settings: GatewaySettings) -> uvicorn.Server:
    """A uvicorn server of ``app`` (the gateway's) on the settings' host and port, with their deadlines."""
    protocol = functools.partial(DeadlineH11Protocol, header_timeout_s=settings.header_timeout_s, body_timeout_s=settings.body_timeout_s)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, http=protocol, log_level="warning")
    return GatewayServer(config, app.state.gateway.stopping)
