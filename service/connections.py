"""Connection bounds that uvicorn and its HTTP parsers do not keep: the HTTP/1.1 protocol ``resworld serve`` runs.

uvicorn never times out a connection that has not finished (or begun) its first request
head, and it has no cap per client address. Its ``H11Protocol`` bounds a request head
only while it is *incomplete* (``h11_max_incomplete_event_size``), so a 100 KB head in
one write passes, and h11 accepts ``Content-Length`` together with
``Transfer-Encoding: chunked`` (the smuggling pair behind a proxy); its
``HttpToolsProtocol`` bounds no head at all. :func:`protocol_class` returns a subclass
of either (``Settings.http_parser``) for one ``Settings`` that adds, per connection:

- a cap on open connections, all and per client address (``max_connections``,
  ``max_connections_per_client``): the connection beyond it gets 503 and is closed;
- a header deadline (``header_timeout_s``): a request head not complete this long after
  the connection opened, or after the head's first byte on a kept-alive connection,
  gets 408 and the connection is closed;
- a head size limit (``max_header_bytes``) on the head's bytes however they arrived:
  431 and closed;
- ``Content-Length`` with ``Transfer-Encoding``: 400 and closed.

Each refusal is the service's error envelope (``service/errors.py``) with
``Connection: close``; these requests never reach the app (or ``/metrics``).
"""

from __future__ import annotations

import asyncio
import json
from typing import Any, Callable

import h11
import httptools
from uvicorn.protocols.http.h11_impl import STATUS_PHRASES

from service.settings import Settings


AMBIGUOUS_FRAMING = "a request may carry Content-Length or Transfer-Encoding, not both"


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
                self._refuse(400, "ambiguous_framing", AMBIGUOUS_FRAMING)
                raise h11.RemoteProtocolError("Content-Length with Transfer-Encoding")
        return event

    def _refuse(self, status: int, code: str, message: str) -> None:
        self.refusal = refusal(status, code, message)


class _Connections:
    """The open transports by client address, for the caps (one per ``protocol_class`` call).

    A websocket upgrade swaps the protocol but keeps the transport, so it still counts
    until it closes.
    """

    def __init__(self) -> None:
        self.by_client: dict[str, set[asyncio.BaseTransport]] = {}

    def count(self, client: str) -> tuple[int, int]:
        """Open transports in all and from ``client`` (the closed ones forgotten on the way)."""
        total = 0
        for address in list(self.by_client):
            live = {t for t in self.by_client[address] if not t.is_closing()}
            if live:
                self.by_client[address] = live
            else:
                del self.by_client[address]
            total += len(live)
        return total, len(self.by_client.get(client, ()))

    def add(self, client: str, transport: asyncio.BaseTransport) -> None:
        self.by_client.setdefault(client, set()).add(transport)


class _Bounds:
    """What both protocols add to uvicorn's: the caps on connection, the header deadline and
    the close with a refusal. A protocol says whether a request head is incomplete
    (:meth:`_head_incomplete`) and arms the deadline when a head begins."""

    settings: Settings
    open_connections: _Connections
    loop: asyncio.AbstractEventLoop
    transport: asyncio.Transport
    client: tuple[str, int] | None
    head_timer: asyncio.TimerHandle | None = None
    # each protocol's own: True while a request head has begun (or none has yet on a new connection) and is not
    # complete, from its parser's state
    _head_incomplete: Callable[[], bool]

    def _admit(self, transport: asyncio.Transport) -> bool:
        """Count the new connection, or refuse it (503, closed) past a cap; arms the deadline of its first head."""
        settings = self.settings
        client = self.client[0] if self.client else ""
        total, mine = self.open_connections.count(client)
        if total >= settings.max_connections or (settings.max_connections_per_client and mine >= settings.max_connections_per_client):
            limit = "connections" if total >= settings.max_connections else "connections from this address"
            retry = (("retry-after", str(settings.retry_after_s)),)
            self._close_with(refusal(503, "too_many_connections", f"the server holds its limit of {limit}; retry later", retry))
            return False
        self.open_connections.add(client, transport)
        self._arm_head_timer()
        return True

    def _arm_head_timer(self) -> None:
        if self.head_timer is None:
            self.head_timer = self.loop.call_later(self.settings.header_timeout_s, self._head_timed_out)

    def _disarm_head_timer(self) -> None:
        if self.head_timer is not None:
            self.head_timer.cancel()
            self.head_timer = None

    def _head_timed_out(self) -> None:
        self.head_timer = None
        if self._head_incomplete() and not self.transport.is_closing():
            message = f"the request head did not arrive within {self.settings.header_timeout_s:g} s; the connection is closed"
            self._close_with(refusal(408, "header_timeout", message))

    def _close_with(self, reply: bytes) -> None:
        self._disarm_head_timer()
        if not self.transport.is_closing():
            self.transport.write(reply)
            self.transport.close()


class _Refused(Exception):
    """Raised from an httptools callback to stop the parse; the reply is the protocol's ``refusal``."""


def protocol_class(settings: Settings) -> type[asyncio.Protocol]:
    """uvicorn's ``http`` protocol for ``settings``: ``uvicorn.run(app, http=protocol_class(settings))``.

    ``settings.http_parser`` picks the parser under the bounds: ``httptools`` (llhttp, in C)
    or ``h11`` (pure Python); both give the same refusals.
    """
    connections = _Connections()
    base = (_h11_protocol if settings.http_parser == "h11" else _httptools_protocol)()
    return type(base.__name__, (base,), {"settings": settings, "open_connections": connections})


def _h11_protocol() -> type[asyncio.Protocol]:
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class ResWorldH11Protocol(_Bounds, H11Protocol):
        """uvicorn's h11 protocol with the connection bounds of ``service.connections``."""

        def __init__(self, *args: Any, **kwargs: Any):
            super().__init__(*args, **kwargs)
            self.conn = GuardedConnection(self.settings.max_header_bytes)

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._admit(transport)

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

        def _head_incomplete(self) -> bool:
            return self.conn.their_state is h11.IDLE

    return ResWorldH11Protocol


def _httptools_protocol() -> type[asyncio.Protocol]:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class ResWorldHttpToolsProtocol(_Bounds, HttpToolsProtocol):
        """uvicorn's httptools protocol with the connection bounds of ``service.connections``.

        The head is measured as llhttp hands it over: while it is incomplete, every byte
        received since it began (llhttp gives a header to the callbacks only once it is
        whole, so a trickled one is counted as it arrives); once complete, its request
        line and header fields as parsed (method, target, version and each ``name: value``
        with their line ends), which leaves out only optional whitespace. llhttp refuses
        ``Content-Length`` with ``Transfer-Encoding`` itself (RFC 9112 6.3); its error is
        answered with the same refusal as h11's.
        """

        def __init__(self, *args: Any, **kwargs: Any):
            super().__init__(*args, **kwargs)
            self.head_done = False  # the current request's head is complete (False between requests)
            self.head_begun = False  # a request head has begun and is not complete yet
            self.head_received = 0  # bytes received for that head so far (its writes, whole)
            self.head_carried = 0  # of them, those from writes before the one being parsed
            self.head_bytes = 0  # the current head's parsed bytes so far
            self.refusal: bytes | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._admit(transport)

        def data_received(self, data: bytes) -> None:
            if self.transport.is_closing():
                return
            self.head_carried = self.head_received  # an incomplete head's bytes from earlier writes
            self._feed(data)
            if self.transport.is_closing() or self.transport.get_protocol() is not self:
                return
            if self.head_begun:  # begun in this write or before, and still incomplete
                self.head_received = self.head_carried + len(data)
                if self.head_received > self.settings.max_header_bytes:
                    self._close_with(refusal(
                        431, "header_too_large", f"the request head exceeds {self.settings.max_header_bytes} bytes"
                    ))

        def _feed(self, data: bytes) -> None:
            """uvicorn's ``data_received``, with llhttp's reason for a refusal kept."""
            self._unset_keepalive_if_required()
            try:
                self.parser.feed_data(data)
            except httptools.HttpParserError as exc:
                if self.refusal is None and "can't be present with" in str(exc):  # llhttp's words for the CL + TE pair
                    self.refusal = refusal(400, "ambiguous_framing", AMBIGUOUS_FRAMING)
                self.send_400_response(str(exc))
            except httptools.HttpParserUpgrade:
                if self._should_upgrade():
                    self.handle_websocket_upgrade()
                else:
                    self._unsupported_upgrade_warning()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm_head_timer()
            super().connection_lost(exc)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self.head_done, self.head_begun, self.head_received, self.head_carried = False, True, 0, 0
            self.head_bytes = len(b" HTTP/1.1\r\n\r\n")  # the request line's separators and the head's end
            self._arm_head_timer()  # a head begun (the idle wait before it is timeout_keep_alive's)

        def on_url(self, url: bytes) -> None:
            super().on_url(url)
            self.head_bytes += len(url)

        def on_header(self, name: bytes, value: bytes) -> None:
            super().on_header(name, value)
            self.head_bytes += len(name) + len(value) + 4  # ": " and the line end

        def on_headers_complete(self) -> None:
            head = self.head_bytes + len(self.parser.get_method())
            if head > self.settings.max_header_bytes:
                self._refuse(431, "header_too_large", f"the request head has {head} bytes; the limit is {self.settings.max_header_bytes}")
            self.head_done, self.head_begun, self.head_received = True, False, 0
            self._disarm_head_timer()
            super().on_headers_complete()

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self.head_done = False

        def send_400_response(self, msg: str) -> None:
            if self.refusal is None:
                self.refusal = refusal(400, "bad_request", "the request is not valid HTTP/1.1")
            self._close_with(self.refusal)

        def _refuse(self, status: int, code: str, message: str) -> None:
            self.refusal = refusal(status, code, message)
            raise _Refused(message)  # llhttp stops and raises HttpParserCallbackError: send_400_response sends it

        def _head_incomplete(self) -> bool:
            return not self.head_done

    return ResWorldHttpToolsProtocol
