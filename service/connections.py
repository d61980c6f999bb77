"""Connection bounds that uvicorn and h11 do not keep: the HTTP/1.1 protocol ``resworld serve`` runs.

uvicorn's ``H11Protocol`` bounds a request head only while it is *incomplete*
(``h11_max_incomplete_event_size``), so a 100 KB head in one write passes; it never
times out a connection that has not finished (or begun) its first request head; it has
no cap per client address; and h11 accepts ``Content-Length`` together with
``Transfer-Encoding: chunked`` (the smuggling pair behind a proxy). :func:`protocol_class`
returns a subclass for one ``Settings`` that adds, per connection:

- a cap on open connections, all and per client address (``max_connections``,
  ``max_connections_per_client``): the connection beyond it gets 503 and is closed;
- a header deadline (``header_timeout_s``): a request head not complete this long after
  the connection opened, or after the head's first byte on a kept-alive connection,
  gets 408 and the connection is closed;
- a head size limit (``max_header_bytes``) on the raw bytes h11 consumed for the head,
  however they arrived: 431 and closed;
- ``Content-Length`` with ``Transfer-Encoding``: 400 and closed.

Each refusal is the service's error envelope (``service/errors.py``) with
``Connection: close``; these requests never reach the app (or ``/metrics``).
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import STATUS_PHRASES, H11Protocol

from service.settings import Settings


def refusal(status: int, code: str, message: str, headers: tuple[tuple[str, str], ...] = ()) -> bytes:
    """A complete ``Connection: close`` HTTP/1.1 reply carrying the error envelope."""
    body = json.dumps({"error": {"code": code, "message": message, "field": None}}, separators=(",", ":")).encode()
    lines = [
        b"HTTP/1.1 %d %s" % (status, STATUS_PHRASES[status]),
        b"content-type: application/json",
        b"content-length: %d" % len(body),
        b"connection: close",
        *(f"{k}: {v}".encode("latin-1") for k, v in headers),
    ]
    return b"\r\n".join(lines) + b"\r\n\r\n" + body


class GuardedConnection(h11.Connection):
    """h11's server connection that also refuses an oversized head and the CL + TE pair.

    The head size is what h11 consumed from its buffer to parse the ``Request``, so it
    counts the raw bytes (whitespace and all) whether they came in one write or many;
    an incomplete head is already bounded by h11's ``max_incomplete_event_size``, which
    ``resworld serve`` sets to the same limit. A refusal raises ``RemoteProtocolError``
    (uvicorn's path for a bad request) and leaves its reply in :attr:`refusal`.
    """

    def __init__(self, max_header_bytes: int):
        super().__init__(h11.SERVER, max_incomplete_event_size=max_header_bytes)
        self.max_header_bytes = max_header_bytes
        self.refusal: bytes | None = None

    def next_event(self) -> Any:
        waiting_for_head = self.their_state is h11.IDLE
        before = len(self.trailing_data[0]) if waiting_for_head else 0
        try:
            event = super().next_event()
        except h11.RemoteProtocolError as exc:
            if exc.error_status_hint == 431:  # h11's own limit: an incomplete head over the buffer
                self._refuse(431, "header_too_large", f"the request head exceeds {self.max_header_bytes} bytes")
            raise
        if waiting_for_head and isinstance(event, h11.Request):
            consumed = before - len(self.trailing_data[0])
            if consumed > self.max_header_bytes:
                self._refuse(431, "header_too_large", f"the request head has {consumed} bytes; the limit is {self.max_header_bytes}")
                raise h11.RemoteProtocolError("request head too large", error_status_hint=431)
            names = {name for name, _ in event.headers}
            if b"content-length" in names and b"transfer-encoding" in names:
                # RFC 9112 6.3: a proxy and this server could frame such a body differently (smuggling)
                self._refuse(400, "ambiguous_framing", "a request may carry Content-Length or Transfer-Encoding, not both")
                raise h11.RemoteProtocolError("Content-Length with Transfer-Encoding")
        return event

    def _refuse(self, status: int, code: str, message: str) -> None:
        self.refusal = refusal(status, code, message)


def protocol_class(settings: Settings) -> type[H11Protocol]:
    """uvicorn's ``http`` protocol for ``settings``: ``uvicorn.run(app, http=protocol_class(settings))``.

    The open transports are tracked here by client address (a websocket upgrade swaps
    the protocol but keeps the transport, so it still counts until it closes).
    """
    open_by_client: dict[str, set[asyncio.BaseTransport]] = {}

    def count(client: str) -> tuple[int, int]:
        total = 0
        for address in list(open_by_client):
            live = {t for t in open_by_client[address] if not t.is_closing()}
            if live:
                open_by_client[address] = live
            else:
                del open_by_client[address]
            total += len(live)
        return total, len(open_by_client.get(client, ()))

    class ResWorldH11Protocol(H11Protocol):
        """uvicorn's HTTP/1.1 protocol with the connection bounds of ``service.connections``."""

        def __init__(self, *args: Any, **kwargs: Any):
            super().__init__(*args, **kwargs)
            self.conn = GuardedConnection(settings.max_header_bytes)
            self.head_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            client = self.client[0] if self.client else ""
            total, mine = count(client)
            if total >= settings.max_connections or (settings.max_connections_per_client and mine >= settings.max_connections_per_client):
                limit = "connections" if total >= settings.max_connections else "connections from this address"
                retry = (("retry-after", str(settings.retry_after_s)),)
                self._close_with(refusal(503, "too_many_connections", f"the server holds its limit of {limit}; retry later", retry))
                return
            open_by_client.setdefault(client, set()).add(transport)
            self._arm_head_timer()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.transport.is_closing():
                return
            if self.conn.their_state is h11.IDLE:
                if self.conn.trailing_data[0]:  # a head begun (the idle wait before it is timeout_keep_alive's)
                    self._arm_head_timer()
            else:
                self._disarm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm_head_timer()
            super().connection_lost(exc)

        def send_400_response(self, msg: str) -> None:
            if self.conn.refusal is None:
                self.conn.refusal = refusal(400, "bad_request", "the request is not valid HTTP/1.1")
            self._close_with(self.conn.refusal)

        def _arm_head_timer(self) -> None:
            if self.head_timer is None:
                self.head_timer = self.loop.call_later(settings.header_timeout_s, self._head_timed_out)

        def _disarm_head_timer(self) -> None:
            if self.head_timer is not None:
                self.head_timer.cancel()
                self.head_timer = None

        def _head_timed_out(self) -> None:
            self.head_timer = None
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                message = f"the request head did not arrive within {settings.header_timeout_s:g} s; the connection is closed"
                self._close_with(refusal(408, "header_timeout", message))

        def _close_with(self, reply: bytes) -> None:
            self._disarm_head_timer()
            if not self.transport.is_closing():
                self.transport.write(reply)
                self.transport.close()

    return ResWorldH11Protocol
