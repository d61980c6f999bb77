"""The viewer: a static page (``GET /viewer``), the live session list and the read-only watch stream.

``add_viewer_routes(router, settings, auth)`` registers

* ``GET /viewer`` (``?session_id=ID`` follows one session; ``&token=KEY`` when the
  service has an api key) and ``GET /viewer/static/{name}``: the page, shipped with
  the package, no build step, nothing loaded from elsewhere;
* ``GET /v1/sessions``: the live sessions of this replica with their newest timestamp;
* ``WS /v1/sessions/{id}/watch``: every committed frame of one session, pushed
  (:mod:`service.watch`). The session id is in the path, so a router that hashes
  sessions sends the watcher to the replica that plans the session.

See ``docs/viewer.md`` (the page) and ``docs/api.md`` (the two endpoints).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import re
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import Response

from service.errors import InvalidInput, NotFound, ServiceError, Unauthorized
from service.schemas import SESSION_ID_MAX_LENGTH, SESSION_ID_PATTERN, ErrorResponse, SessionList, SessionSummary
from service.settings import Settings

log = logging.getLogger("resworld.service.viewer")

STATIC = Path(__file__).resolve().parent / "static"
MEDIA_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8"}
# what the page may load: its own three files, nothing else under static/
STATIC_FILES = ("index.html", "viewer.js", "viewer.css")
# CSP: the page talks only to this origin; thumbnails arrive as data: URLs
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self' ws: wss:; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
CLOSE_POLICY = 1008  # bad token or session id
CLOSE_TRY_AGAIN = 1013  # the watcher limit is reached
_SESSION_ID = re.compile(SESSION_ID_PATTERN.rstrip("$") + r"\Z")


def _file(name: str) -> Response:
    if name not in STATIC_FILES:
        raise NotFound(f"no viewer file {name!r}", "name")
    path = STATIC / name
    return Response(
        path.read_bytes(),
        media_type=MEDIA_TYPES[path.suffix],
        headers={"Cache-Control": "no-cache", "Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff"},
    )


def _token_ok(websocket: WebSocket, key: str) -> bool:
    """A bearer header or, since browsers cannot set websocket headers, a ``token`` query parameter."""
    header = websocket.headers.get("authorization") or ""
    given = header[7:].strip() if header.lower().startswith("bearer ") else websocket.query_params.get("token")
    return given is not None and hmac.compare_digest(given.encode(), key.encode())


def add_viewer_routes(router: APIRouter, settings: Settings, auth: list[Any]) -> None:
    """Register the viewer's routes on ``router``; ``auth`` are the API's auth dependencies."""
    key = settings.api_key.get_secret_value() if settings.api_key else None

    @router.get("/viewer", response_class=Response, include_in_schema=False)
    async def viewer_page() -> Response:
        # the page holds no data; it reads ?session_id and ?token itself
        return _file("index.html")

    @router.get("/viewer/static/{name}", response_class=Response, include_in_schema=False)
    async def viewer_file(name: str) -> Response:
        return _file(name)

    @router.get("/v1/sessions", response_model=SessionList, responses={401: {"model": ErrorResponse}}, dependencies=auth)
    async def list_sessions(request: Request) -> SessionList:
        """The live sessions of this replica (its hot copies), newest timestamp and watchers of each."""
        service = request.app.state.service
        out = []
        for sid in service.store.ids():
            state = service.store.get(sid)  # an expired idle session is evicted on the way
            if state is not None:
                h = state.history
                out.append(
                    SessionSummary(
                        session_id=sid,
                        last_timestamp=h.last_timestamp,
                        history_length=len(h.entries),
                        watchers=service.watch.watchers(sid),
                    )
                )
        return SessionList(sessions=out)

    @router.websocket("/v1/sessions/{session_id}/watch")
    async def watch(websocket: WebSocket, session_id: str) -> None:
        await _watch(websocket, session_id, key)


async def _watch(websocket: WebSocket, session_id: str, key: str | None) -> None:
    """Push every committed frame of ``session_id``; read-only (client messages are ignored).

    A refused watch gets one error envelope, then close code 1008 (token, session id)
    or 1013 (watcher limit: try again later).
    """
    service = websocket.app.state.service
    await websocket.accept()
    fatal: ServiceError | None = None
    close_code = CLOSE_POLICY
    watcher = None
    if key is not None and not _token_ok(websocket, key):
        fatal = Unauthorized()
    elif len(session_id) > SESSION_ID_MAX_LENGTH or not _SESSION_ID.match(session_id):
        fatal = InvalidInput(f"session id must match {SESSION_ID_PATTERN}", "session_id", code="bad_session_id")
    else:
        try:
            watcher = service.watch.open(session_id)
        except ServiceError as exc:
            fatal, close_code = exc, CLOSE_TRY_AGAIN
    if fatal is not None or watcher is None:
        assert fatal is not None, "a refused watch has its reason"
        service.metrics.failures.labels(fatal.code).inc()
        with contextlib.suppress(WebSocketDisconnect, RuntimeError):
            await websocket.send_text(json.dumps(fatal.envelope()))
            await websocket.close(code=close_code)
        return

    async def push() -> None:
        await websocket.send_text(json.dumps({"type": "hello", "session_id": session_id, "model": service.model_ref.model_dump()}))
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


__all__ = ["add_viewer_routes"]
