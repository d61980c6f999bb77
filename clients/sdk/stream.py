"""Websocket streaming of one session: ``WS /v1/sessions/{id}/stream`` (``websockets``).

One frame per message, one reply per frame, in order. ``send`` is submit + receive;
``submit``/``receive`` pipeline several frames. The message encoding (JSON text or
msgpack binary) picks the reply's encoding. A frame the service refuses comes back
as an error envelope, raised here as :class:`clients.sdk.wire.APIError`
(``status=None``); the stream stays usable.

    with client.stream("car-1") as s:          # sync
        result = s.send(frame)
    async with aclient.stream("car-1") as s:   # async
        result = await s.send(frame)

The blocking stream survives the loss of its replica: a connection that drops without
a close frame (the replica died behind a router) or that the service closes with
1011/1012/1013 is opened again (:class:`ReconnectPolicy`), and every frame whose reply
had not arrived is sent again, in order. A re-sent frame the service had committed is
answered as an idempotent replay, one it had not is planned afresh from the shared
history, so the caller still sees exactly one reply per frame, in order.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from typing import Any

import msgpack

from service.schemas import FrameBase, FrameResult

from .frames import to_stream_frame
from .wire import APIError, ResWorldError, check_encoding, encode, error_from_payload

MAX_MESSAGE_BYTES = 16 * 1024 * 1024
# close codes after which the same stream may go on elsewhere: internal error, service restart, try again later
RETRYABLE_CLOSE_CODES = frozenset({1011, 1012, 1013})


@dataclass(frozen=True)
class ReconnectPolicy:
    """How a :class:`SessionStream` opens its websocket again after losing it.

    Attempt ``n`` (0-based) waits ``min(backoff_s * 2**(n - 1), max_wait_s)`` first
    (attempt 0 none: a router sends it to a live replica at once); after
    ``max_attempts`` failed opens, or once ``max_total_s`` has passed since the
    connection was lost, the last error is raised. ``max_attempts=0`` disables it.
    """

    max_attempts: int = 5
    backoff_s: float = 0.25
    max_wait_s: float = 5.0
    max_total_s: float = 30.0

    def wait_s(self, attempt: int) -> float:
        return 0.0 if attempt == 0 else min(self.backoff_s * 2 ** (attempt - 1), self.max_wait_s)

    def waits(self, clock: Callable[[], float]) -> Iterator[float]:
        """The wait before each attempt, from now, while attempts and ``max_total_s`` last."""
        start = clock()
        for attempt in range(self.max_attempts):
            wait = self.wait_s(attempt)
            if clock() - start + wait > self.max_total_s:
                return
            yield wait


NO_RECONNECT = ReconnectPolicy(max_attempts=0)


def is_retryable_close(closed: Exception) -> bool:
    """A lost connection (no close frame either way) or a close the service means as "go on elsewhere"."""
    rcvd, sent = getattr(closed, "rcvd", None), getattr(closed, "sent", None)
    if rcvd is None:
        return sent is None  # the peer vanished; a close we started ourselves is final
    return rcvd.code in RETRYABLE_CLOSE_CODES


def websocket_url(base_url: str) -> str:
    """``http(s)://host:port`` -> ``ws(s)://host:port``."""
    if base_url.startswith("https://"):
        return "wss://" + base_url[len("https://") :]
    if base_url.startswith("http://"):
        return "ws://" + base_url[len("http://") :]
    return base_url


def stream_path(session_id: str) -> str:
    return f"/v1/sessions/{session_id}/stream"


def _ws_headers(headers: dict[str, str]) -> dict[str, str]:
    # the websockets library sets its own User-Agent; passing one twice is an error there
    return {k: v for k, v in headers.items() if k.lower() != "user-agent"}


def encode_message(frame: FrameBase, encoding: str, all_modes: bool = False) -> str | bytes:
    """A frame as one websocket message: JSON text or msgpack bytes."""
    data = encode(to_stream_frame(frame, all_modes), encoding)
    return data.decode() if encoding == "json" else data


def decode_reply(message: str | bytes) -> FrameResult:
    """One reply message as a FrameResult; an error envelope raises APIError."""
    try:
        payload: Any = msgpack.unpackb(message, raw=False) if isinstance(message, bytes) else json.loads(message)
    except Exception as exc:
        raise ResWorldError(f"unreadable stream reply: {type(exc).__name__}: {exc}") from None
    err = error_from_payload(payload, None)
    if err is not None:
        raise err
    return FrameResult.model_validate(payload)


def _raise_envelope(message: str | bytes, closed: Exception) -> None:
    """Raise the error envelope a closing service left behind, else ``closed``."""
    try:
        decode_reply(message)
    except APIError as err:
        raise err from closed
    except ResWorldError:
        pass
    raise closed


class SessionStream:
    """A blocking websocket stream of one session; build with ``ResWorldClient.stream``.

    Args:
        url: the stream's ``ws(s)://`` URL.
        session_id: the session (also sent as ``X-Session-Id``, the router's key).
        headers: upgrade request headers (API key).
        encoding: ``json`` or ``msgpack`` messages.
        timeout_s: how long ``receive`` waits for one reply (None: forever).
        open_timeout_s: how long one opening handshake may take.
        reconnect: what to do when the connection is lost (:class:`ReconnectPolicy`).
        sleep, clock: the waits between reconnect attempts and the time they are measured by.
    """

    def __init__(
        self,
        url: str,
        session_id: str,
        headers: dict[str, str],
        encoding: str,
        timeout_s: float | None,
        open_timeout_s: float = 10.0,
        reconnect: ReconnectPolicy | None = None,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.url = url
        self.session_id = session_id
        self._headers = {**_ws_headers(headers), "X-Session-Id": session_id}  # the routing key behind a router
        self.encoding = check_encoding(encoding)
        self.timeout_s = timeout_s
        self.open_timeout_s = open_timeout_s
        self.reconnect = reconnect or ReconnectPolicy()
        self._sleep = sleep
        self._clock = clock
        self._unanswered: deque[str | bytes] = deque()  # sent, reply not yet received: re-sent after a reconnect
        self.reconnects = 0
        self._ws: Any = self._open()

    @classmethod
    def connect(cls, ws_base: str, session_id: str, *args: Any, **kwargs: Any) -> "SessionStream":
        """The stream of ``session_id`` under the service's ``ws(s)://`` base; the rest as for the constructor."""
        return cls(ws_base + stream_path(session_id), session_id, *args, **kwargs)

    def _open(self) -> Any:
        from websockets.sync.client import connect

        # websockets >= 17.1 asks direct (non-`with`) use to say so; older versions have no flag
        direct = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}
        return connect(self.url, additional_headers=self._headers, open_timeout=self.open_timeout_s, max_size=MAX_MESSAGE_BYTES, **direct)

    @property
    def pending(self) -> int:
        """Frames sent whose replies have not been received."""
        return len(self._unanswered)

    @property
    def replica_id(self) -> str | None:
        """``X-Replica-Id`` of the replica the current connection reached."""
        return self._ws.response.headers.get("x-replica-id")

    def __enter__(self) -> "SessionStream":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._ws.close()

    def submit(self, frame: FrameBase, all_modes: bool = False) -> None:
        """Send one frame without waiting for its reply."""
        self.submit_encoded(encode_message(frame, self.encoding, all_modes))

    def submit_encoded(self, message: str | bytes) -> None:
        """Send an already encoded message (``encode_message``)."""
        from websockets.exceptions import ConnectionClosed

        self._unanswered.append(message)
        try:
            self._ws.send(message)
        except ConnectionClosed as closed:
            if not (is_retryable_close(closed) and self.reconnect.max_attempts > 0):
                self._unanswered.pop()
                # the service closes a refused stream (bad key or session id) after one error message
                try:
                    last = self._ws.recv(timeout=0)
                except Exception:
                    raise closed from None
                _raise_envelope(last, closed)
            self._resume(closed)  # re-sends this message too

    def receive(self) -> FrameResult:
        """The reply to the oldest submitted frame (APIError if it was refused)."""
        from websockets.exceptions import ConnectionClosed

        if not self._unanswered:
            raise ResWorldError("no frame awaits a reply (submit one first)")
        resumes = 0
        while True:
            try:
                message = self._ws.recv(timeout=self.timeout_s)
                break
            except ConnectionClosed as closed:
                # bounded here too: a replica that takes the stream and dies again every time
                if not (is_retryable_close(closed) and resumes < self.reconnect.max_attempts):
                    raise
                resumes += 1
                self._resume(closed)
        self._unanswered.popleft()
        return decode_reply(message)

    def send(self, frame: FrameBase, all_modes: bool = False) -> FrameResult:
        self.submit(frame, all_modes)
        return self.receive()

    def _resume(self, lost: Exception) -> None:
        """Open the stream again and re-send every unanswered frame, oldest first.

        Replies that arrived before the loss were taken already (each frame leaves
        ``_unanswered`` with its reply), so every frame still there gets exactly one
        reply, from the new connection.
        """
        from websockets.exceptions import ConnectionClosed, InvalidHandshake

        error: Exception = lost
        for wait in self.reconnect.waits(self._clock):
            if wait > 0:
                self._sleep(wait)
            try:
                ws = self._open()
            except (OSError, TimeoutError, InvalidHandshake) as exc:  # no replica reachable yet, or the router's 502/503
                error = exc
                continue
            try:
                self._ws.close()  # the old connection's resources; the connection itself is gone
            except Exception:
                pass
            self._ws = ws
            self.reconnects += 1
            try:
                for message in self._unanswered:
                    ws.send(message)
            except ConnectionClosed as closed:
                if not is_retryable_close(closed):
                    raise
                error = closed
                continue
            return
        raise ResWorldError(f"stream of session {self.session_id!r} lost and not reopened: {type(error).__name__}: {error}") from error


class AsyncSessionStream:
    """An asyncio websocket stream of one session; ``async with client.stream(id) as s``.

    Reconnects as :class:`SessionStream` does: a lost connection or a 1011/1012/1013 close
    opens the stream again (``reconnect``'s attempts and backoff, waited with ``sleep``)
    and re-sends every unanswered frame, oldest first, so every frame gets one reply.
    """

    def __init__(
        self,
        ws_base: str,
        session_id: str,
        headers: dict[str, str],
        encoding: str,
        timeout_s: float | None,
        open_timeout_s: float = 10.0,
        reconnect: ReconnectPolicy | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        clock: Callable[[], float] = time.monotonic,
    ):
        self._url = ws_base + stream_path(session_id)
        self._headers = {**_ws_headers(headers), "X-Session-Id": session_id}  # the routing key behind a router
        self._open_timeout_s = open_timeout_s
        self._ws: Any = None
        self.session_id = session_id
        self.encoding = check_encoding(encoding)
        self.timeout_s = timeout_s
        self.reconnect = reconnect or ReconnectPolicy()
        self._sleep = sleep
        self._clock = clock
        self._unanswered: deque[str | bytes] = deque()  # sent, reply not yet received: re-sent after a reconnect
        self.reconnects = 0

    @property
    def pending(self) -> int:
        """Frames sent whose replies have not been received."""
        return len(self._unanswered)

    @property
    def replica_id(self) -> str | None:
        """``X-Replica-Id`` of the replica the current connection reached."""
        return None if self._ws is None else self._ws.response.headers.get("x-replica-id")

    async def _connect(self) -> Any:
        from websockets.asyncio.client import connect

        return await connect(self._url, additional_headers=self._headers, open_timeout=self._open_timeout_s, max_size=MAX_MESSAGE_BYTES)

    async def open(self) -> "AsyncSessionStream":
        if self._ws is None:
            self._ws = await self._connect()
        return self

    async def __aenter__(self) -> "AsyncSessionStream":
        return await self.open()

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._ws is not None:
            ws, self._ws = self._ws, None
            await ws.close()
        self._unanswered.clear()

    def _check_open(self) -> None:
        if self._ws is None:
            raise ResWorldError("the stream is not open (use `async with` or `await stream.open()`)")

    async def submit(self, frame: FrameBase, all_modes: bool = False) -> None:
        await self.submit_encoded(encode_message(frame, self.encoding, all_modes))

    async def submit_encoded(self, message: str | bytes) -> None:
        from websockets.exceptions import ConnectionClosed

        self._check_open()
        self._unanswered.append(message)
        try:
            await self._ws.send(message)
        except ConnectionClosed as closed:
            if not (is_retryable_close(closed) and self.reconnect.max_attempts > 0):
                self._unanswered.pop()
                # the service closes a refused stream (bad key or session id) after one error message
                try:
                    async with asyncio.timeout(0.1):
                        last = await self._ws.recv()
                except Exception:
                    raise closed from None
                _raise_envelope(last, closed)
            await self._resume(closed)  # re-sends this message too

    async def receive(self) -> FrameResult:
        """The reply to the oldest submitted frame (APIError if it was refused)."""
        from websockets.exceptions import ConnectionClosed

        self._check_open()
        if not self._unanswered:
            raise ResWorldError("no frame awaits a reply (submit one first)")
        resumes = 0
        while True:
            try:
                async with asyncio.timeout(self.timeout_s):
                    message = await self._ws.recv()
                break
            except ConnectionClosed as closed:
                # bounded here too: a replica that takes the stream and dies again every time
                if not (is_retryable_close(closed) and resumes < self.reconnect.max_attempts):
                    raise
                resumes += 1
                await self._resume(closed)
        self._unanswered.popleft()
        return decode_reply(message)

    async def send(self, frame: FrameBase, all_modes: bool = False) -> FrameResult:
        await self.submit(frame, all_modes)
        return await self.receive()

    async def _resume(self, lost: Exception) -> None:
        """:meth:`SessionStream._resume` on the event loop: open again, re-send the unanswered frames."""
        from websockets.exceptions import ConnectionClosed, InvalidHandshake

        error: Exception = lost
        for wait in self.reconnect.waits(self._clock):
            if wait > 0:
                await self._sleep(wait)
            try:
                ws = await self._connect()
            except (OSError, TimeoutError, InvalidHandshake) as exc:  # no replica reachable yet, or the router's 502/503
                error = exc
                continue
            try:
                await self._ws.close()  # the old connection's resources; the connection itself is gone
            except Exception:
                pass
            self._ws = ws
            self.reconnects += 1
            try:
                for message in self._unanswered:
                    await ws.send(message)
            except ConnectionClosed as closed:
                if not is_retryable_close(closed):
                    raise
                error = closed
                continue
            return
        raise ResWorldError(f"stream of session {self.session_id!r} lost and not reopened: {type(error).__name__}: {error}") from error


__all__ = [
    "APIError",
    "AsyncSessionStream",
    "NO_RECONNECT",
    "ReconnectPolicy",
    "SessionStream",
    "decode_reply",
    "encode_message",
    "websocket_url",
]
