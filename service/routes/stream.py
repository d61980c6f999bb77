"""The websockets: ``/v1/sessions/{id}/stream`` (plan frame by frame) and ``/watch`` (follow a session).

Both check the api key and the session id once, at the start: a refused socket gets
one error envelope and then a close code (1008: token or session id; 1013: the
watcher limit, try again later). The session id is in the path, so a router that
hashes sessions sends both to the replica that plans the session.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel

from service.auth import api_key, websocket_authorized
from service.body import encode_message, parse_off_loop
from service.errors import InternalError, InvalidInput, PayloadTooLarge, ServiceError, Unauthorized
from service.planner import PlanService
from service.schemas import StreamFrame, session_id_problem
from service.settings import Settings

log = logging.getLogger("resworld.service")

CLOSE_POLICY = 1008  # bad token or session id
CLOSE_TRY_AGAIN = 1013  # the watcher limit is reached


def stream_router(settings: Settings) -> APIRouter:
    """The two websocket routes (they check the api key themselves: no HTTP dependency runs on a websocket)."""
    router = APIRouter()
    key = api_key(settings)

    @router.websocket("/v1/sessions/{session_id}/stream")
    async def stream(websocket: WebSocket, session_id: str) -> None:
        await _stream(websocket, session_id, key, settings.max_body_bytes)

    @router.websocket("/v1/sessions/{session_id}/watch")
    async def watch(websocket: WebSocket, session_id: str) -> None:
        await _watch(websocket, session_id, key)

    return router


def _refusal(websocket: WebSocket, session_id: str, key: str | None) -> ServiceError | None:
    """Why this socket may not go on (``None``: it may)."""
    if not websocket_authorized(key, websocket.headers, websocket.query_params):
        return Unauthorized()
    problem = session_id_problem(session_id)
    if problem is not None:
        return InvalidInput(problem, "session_id", code="bad_session_id")
    return None


async def _refuse(websocket: WebSocket, service: PlanService, error: ServiceError, close_code: int) -> None:
    service.metrics.failures.labels(error.code).inc()
    with contextlib.suppress(WebSocketDisconnect, RuntimeError):
        await websocket.send_text(json.dumps(error.envelope()))
        await websocket.close(code=close_code)


async def _accept(websocket: WebSocket, session_id: str, key: str | None) -> PlanService | None:
    """Accept the socket, then close it with the policy code if the session id or key is refused."""
    service: PlanService = websocket.app.state.service
    await websocket.accept()
    refused = _refusal(websocket, session_id, key)
    if refused is not None:
        await _refuse(websocket, service, refused, CLOSE_POLICY)
        return None
    return service


async def _stream(websocket: WebSocket, session_id: str, key: str | None, max_bytes: int) -> None:
    """One frame per message (JSON text or msgpack binary), one reply per frame, in order.

    A bad message gets an error envelope and the stream goes on; the reply uses the
    message's encoding.
    """
    service = await _accept(websocket, session_id, key)
    if service is None:
        return
    while True:
        try:
            message = await websocket.receive()
        except WebSocketDisconnect:
            return
        if message["type"] == "websocket.disconnect":
            return
        arrival = time.perf_counter()
        binary = message.get("bytes") is not None
        data = message["bytes"] if binary else (message.get("text") or "").encode()
        status = "200"
        payload: dict[str, Any] | BaseModel
        try:
            if len(data) > max_bytes:
                raise PayloadTooLarge(f"message of {len(data)} bytes; the limit is {max_bytes}")
            with service.gate.admit(len(data)):
                frame = await parse_off_loop(StreamFrame, data, binary, service.settings.inline_parse_max_bytes_msgpack)
                if frame.session_id is not None and frame.session_id != session_id:
                    raise InvalidInput(
                        f"session_id {frame.session_id!r} differs from the stream's {session_id!r}", "session_id", code="session_mismatch"
                    )
                (payload,) = await service.plan([(session_id, frame, "")], frame.all_modes, arrival)
        except ServiceError as exc:
            status = str(exc.status)
            service.metrics.failures.labels(exc.code).inc()
            payload = exc.envelope()
        except Exception:
            log.exception("stream message failed")
            error = InternalError()
            status = "500"
            service.metrics.failures.labels(error.code).inc()
            payload = error.envelope()
        service.metrics.requests.labels("stream", status).inc()
        service.metrics.latency.labels("stream").observe(time.perf_counter() - arrival)
        try:
            out = encode_message(payload, binary)
            await (websocket.send_bytes(out) if isinstance(out, bytes) else websocket.send_text(out))
        except (WebSocketDisconnect, RuntimeError):
            return


async def _watch(websocket: WebSocket, session_id: str, key: str | None) -> None:
    """Push every committed frame of ``session_id`` (:mod:`service.watch`); client messages are ignored."""
    service = await _accept(websocket, session_id, key)
    if service is None:
        return
    try:
        watcher = service.watch.open(session_id)
    except ServiceError as exc:
        await _refuse(websocket, service, exc, CLOSE_TRY_AGAIN)
        return

    async def push() -> None:
        # known: the session exists (this replica's copy or the shared store's); a watcher of one that does
        # not exist yet stays open and gets its first frame when a client sends it
        known = await service.session_info(session_id) is not None
        hello = {"type": "hello", "session_id": session_id, "known": known, "model": service.model_ref.model_dump()}
        await websocket.send_text(json.dumps(hello))
        while True:
            frame = await watcher.next()
            await websocket.send_text(await frame.message(watcher.dropped))

    def pushed(task: asyncio.Task) -> None:
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            if not isinstance(exc, (WebSocketDisconnect, RuntimeError)):  # the peer went away mid-send
                log.error("watch of %s failed", session_id, exc_info=exc)

    # frames go out on their own task; this one reads, which is how a departed watcher is noticed
    pusher = asyncio.ensure_future(push())
    pusher.add_done_callback(pushed)
    try:
        while not pusher.done():
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        service.watch.close(watcher)
        pusher.cancel()
