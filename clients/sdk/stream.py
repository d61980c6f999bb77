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
"""

from __future__ import annotations

import asyncio
import inspect
import json
from typing import Any

import msgpack

from service.schemas import FrameBase, FrameResult

from .frames import to_stream_frame
from .wire import APIError, ResWorldError, check_encoding, encode, error_from_payload

MAX_MESSAGE_BYTES = 16 * 1024 * 1024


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
    """A blocking websocket stream of one session; build with ``ResWorldClient.stream``."""

    def __init__(self, ws: Any, session_id: str, encoding: str, timeout_s: float | None):
        self._ws = ws
        self.session_id = session_id
        self.encoding = check_encoding(encoding)
        self.timeout_s = timeout_s
        self.pending = 0

    @classmethod
    def connect(
        cls, ws_base: str, session_id: str, headers: dict[str, str], encoding: str, timeout_s: float | None, open_timeout_s: float = 10.0
    ) -> "SessionStream":
        from websockets.sync.client import connect

        # websockets >= 17.1 asks direct (non-`with`) use to say so; older versions have no flag
        direct = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}
        ws = connect(
            ws_base + stream_path(session_id),
            additional_headers={**_ws_headers(headers), "X-Session-Id": session_id},
            open_timeout=open_timeout_s,
            max_size=MAX_MESSAGE_BYTES,
            **direct,
        )
        return cls(ws, session_id, encoding, timeout_s)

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

        try:
            self._ws.send(message)
        except ConnectionClosed as closed:
            # the service closes a refused stream (bad key or session id) after one error message
            try:
                last = self._ws.recv(timeout=0)
            except Exception:
                raise closed from None
            _raise_envelope(last, closed)
        self.pending += 1

    def receive(self) -> FrameResult:
        """The reply to the oldest submitted frame (APIError if it was refused)."""
        message = self._ws.recv(timeout=self.timeout_s)
        self.pending = max(0, self.pending - 1)
        return decode_reply(message)

    def send(self, frame: FrameBase, all_modes: bool = False) -> FrameResult:
        self.submit(frame, all_modes)
        return self.receive()


class AsyncSessionStream:
    """An asyncio websocket stream of one session; ``async with client.stream(id) as s``."""

    def __init__(self, ws_base: str, session_id: str, headers: dict[str, str], encoding: str, timeout_s: float | None, open_timeout_s: float = 10.0):
        self._url = ws_base + stream_path(session_id)
        self._headers = {**_ws_headers(headers), "X-Session-Id": session_id}  # the routing key behind a router
        self._open_timeout_s = open_timeout_s
        self._ws: Any = None
        self.session_id = session_id
        self.encoding = check_encoding(encoding)
        self.timeout_s = timeout_s
        self.pending = 0

    async def open(self) -> "AsyncSessionStream":
        from websockets.asyncio.client import connect

        if self._ws is None:
            self._ws = await connect(self._url, additional_headers=self._headers, open_timeout=self._open_timeout_s, max_size=MAX_MESSAGE_BYTES)
        return self

    async def __aenter__(self) -> "AsyncSessionStream":
        return await self.open()

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._ws is not None:
            ws, self._ws = self._ws, None
            await ws.close()
        self.pending = 0

    async def submit(self, frame: FrameBase, all_modes: bool = False) -> None:
        await self.submit_encoded(encode_message(frame, self.encoding, all_modes))

    async def submit_encoded(self, message: str | bytes) -> None:
        from websockets.exceptions import ConnectionClosed

        if self._ws is None:
            raise ResWorldError("the stream is not open (use `async with` or `await stream.open()`)")
        try:
            await self._ws.send(message)
        except ConnectionClosed as closed:
            try:
                async with asyncio.timeout(0.1):
                    last = await self._ws.recv()
            except Exception:
                raise closed from None
            _raise_envelope(last, closed)
        self.pending += 1

    async def receive(self) -> FrameResult:
        if self._ws is None:
            raise ResWorldError("the stream is not open (use `async with` or `await stream.open()`)")
        async with asyncio.timeout(self.timeout_s):
            message = await self._ws.recv()
        self.pending = max(0, self.pending - 1)
        return decode_reply(message)

    async def send(self, frame: FrameBase, all_modes: bool = False) -> FrameResult:
        await self.submit(frame, all_modes)
        return await self.receive()


__all__ = ["APIError", "AsyncSessionStream", "SessionStream", "decode_reply", "encode_message", "websocket_url"]
