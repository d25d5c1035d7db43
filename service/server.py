"""The gateway's HTTP server: uvicorn with deadlines for a request's headers and its body.

uvicorn closes idle keep-alive connections but gives a client that sends its headers (or its
body) a byte at a time all the time it likes, so a few hundred stalled connections hold the
gateway's sockets and memory. :class:`DeadlineH11Protocol` closes a connection whose request
headers have not all arrived ``header_timeout_s`` after the request's first byte (or after
the connection opened), and one whose body has not ended ``body_timeout_s`` after its
headers. A route that reads its body answers 408 itself first (:func:`service.bodies.read_body`
has the same deadline, from a moment later); the protocol's deadline is the backstop for the
rest, and answers the 408 itself when no response has begun (a host so loaded that the
route's own came too late), so that a stalled client reads the refusal, not a bare close.

A refusal sent before the body is read (401 from the headers, 413 from a Content-Length, 429
from the point budget) ends the response while the client is still sending. When the
connection cannot be kept (the client asked ``Connection: close``, as urllib always does),
uvicorn closes it at once, the kernel answers the unread bytes with a reset, and a client
still in its send fails there ("Broken pipe", "Connection reset") without reading the answer.
The protocol closes such a connection as nginx's lingering close does: it reads the rest of
the body and drops it, up to ``linger_bytes`` and within the body deadline, and closes once
the client has (or at either bound).
"""

from __future__ import annotations

import asyncio
import functools
import json
from collections.abc import Callable

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import GatewaySettings

#: seconds a route that reads its body has to answer its 408 before the protocol closes the connection
_BACKSTOP_GRACE_S = 1.0


def body_timeout_response(timeout_s: float) -> bytes:
    """The 408 the protocol answers for a body that did not come in time, as a route's
    (``{"detail": {"reason": "body_timeout", ...}}``), closing the connection."""
    body = json.dumps({"detail": {"reason": "body_timeout", "message": f"the body did not all come within {timeout_s:g} s"}}, separators=(",", ":")).encode()
    head = f"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\ncontent-length: {len(body)}\r\nconnection: close\r\n\r\n"
    return head.encode() + body


class _LingeringTransport:
    """A connection's transport as uvicorn's request cycle holds it, whose ``close`` lingers
    (:meth:`DeadlineH11Protocol.close_or_linger`); everything else is the transport's."""

    def __init__(self, transport, protocol: DeadlineH11Protocol):
        self._transport, self._protocol = transport, protocol

    def close(self) -> None:
        self._protocol.close_or_linger()

    def is_closing(self) -> bool:
        # lingering, the connection is closing: uvicorn then arms no keep-alive timer on it
        return self._protocol.lingering or self._transport.is_closing()

    def __getattr__(self, name):
        return getattr(self._transport, name)


class DeadlineH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header deadline and a body deadline per request, and a
    lingering close after a refusal sent before the body was read."""

    def __init__(self, *args, header_timeout_s: float, body_timeout_s: float, linger_bytes: int = 64 << 20,
                 on_body_timeout: Callable[[str], None] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.header_timeout_s, self.body_timeout_s, self.linger_bytes = header_timeout_s, body_timeout_s, linger_bytes
        self.on_body_timeout = on_body_timeout  # called with the request's path when the protocol answers its 408
        self._deadline: asyncio.TimerHandle | None = None
        self._waiting_for: str | None = None  # "headers" or "body", while a deadline runs
        self.lingering = False
        self._lingered = 0  # bytes read and dropped while lingering
        self._raw = None

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._raw = transport
        self.transport = _LingeringTransport(transport, self)  # what each request cycle is given
        self._arm("headers", self.header_timeout_s)

    def connection_lost(self, exc) -> None:
        self._disarm()
        self.lingering = False
        super().connection_lost(exc)

    def close_or_linger(self) -> None:
        """Close the connection, unless a response has ended while the client is still
        sending its request's body: then read and drop the rest first (the body deadline,
        which runs on, and ``linger_bytes`` bound it), and close when the client does."""
        raw = self._raw
        if self.lingering or raw.is_closing():
            raw.close()
            return
        still_sending = self.conn.their_state is h11.SEND_BODY and self.cycle is not None and self.cycle.response_complete
        if not still_sending or self.linger_bytes == 0:
            raw.close()
            return
        self.lingering = True
        if self._waiting_for != "body":
            self._arm("body", self.body_timeout_s + _BACKSTOP_GRACE_S)
        raw.resume_reading()  # uvicorn pauses reading a body the app does not read

    def shutdown(self) -> None:
        self.linger_bytes = 0  # the server is stopping: no connection outlives it
        super().shutdown()

    def data_received(self, data: bytes) -> None:
        if self.lingering:
            self._lingered += len(data)
            if self._lingered > self.linger_bytes:
                self.logger.info("closed a connection from %s: over %d bytes of a refused body", self.client, self.linger_bytes)
                self._raw.close()
            return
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
        if self._raw.is_closing():
            return
        self.logger.info("closed a connection from %s: its request %s did not arrive in time", self.client, what)
        cycle = self.cycle
        if what == "body" and not self.lingering and cycle is not None and not cycle.response_started:
            self._raw.write(body_timeout_response(self.body_timeout_s))
            if self.on_body_timeout is not None:
                self.on_body_timeout(cycle.scope["path"])
        self._raw.close()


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
    from service.gateway import http_entry

    stats = app.state.gateway.stats
    protocol = functools.partial(DeadlineH11Protocol, header_timeout_s=settings.header_timeout_s, body_timeout_s=settings.body_timeout_s,
                                 linger_bytes=settings.linger_bytes, on_body_timeout=lambda path: stats.reject(http_entry(path), "body_timeout"))
    config = uvicorn.Config(app, host=settings.host, port=settings.port, http=protocol, log_level="warning")
    return GatewayServer(config, app.state.gateway.stopping)
