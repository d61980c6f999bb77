"""The HTTP/websocket front of the service: ``create_app(settings)`` and its routes.

Routes are thin: read and parse the body (JSON or msgpack, size-limited), hand the
frames to :class:`service.planner.PlanService`, encode the reply. Long-lived
objects are built in :func:`lifespan` and kept on ``app.state.service``; the model
loads and warms up in the background, and ``/readyz`` turns ready only after that.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import hmac
import json
import logging
import re
import time
import uuid
from typing import Annotated, Any, AsyncIterator, Callable

import msgpack
from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from resworld_runtime.manifest import Manifest
from resworld import __version__
from service.errors import (
    BadRequest,
    InternalError,
    InvalidInput,
    NotFound,
    PayloadTooLarge,
    ServiceError,
    Unauthorized,
    UnsupportedMediaType,
    field_path,
)
from service.limits import Ticket
from service.planner import PlanService
from service.schemas import (
    SESSION_ID_MAX_LENGTH,
    SESSION_ID_PATTERN,
    DeletedSession,
    ErrorResponse,
    HealthStatus,
    ModelInfo,
    PlanResponse,
    ReadyStatus,
    SessionInfo,
    StreamFrame,
    plan_request_model,
)
from service.settings import Settings
from service.validation import FIELD_CODES, from_validation_error
from service.viewer import add_viewer_routes

log = logging.getLogger("resworld.service")

REQUEST_ID_HEADER = "X-Request-ID"
REPLICA_ID_HEADER = "X-Replica-Id"
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
PARSE_OFF_LOOP_BYTES = 256 * 1024  # larger bodies are parsed on a worker thread, not the event loop
_SESSION_ID = re.compile(SESSION_ID_PATTERN.rstrip("$") + r"\Z")
_REQUEST_ID = re.compile(r"[A-Za-z0-9_.:-]{1,128}\Z")
request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("resworld_request_id", default="-")

ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        400: "unparsable body (bad_json, bad_msgpack)",
        401: "missing or wrong bearer token",
        404: "unknown session or route",
        408: "the body did not arrive within body_timeout_s (body_timeout); the connection is closed",
        409: "out-of-order or duplicate timestamp",
        413: "body, image or frame count over the limit",
        415: "unsupported content type",
        422: "a field is invalid or the model's output is not finite; `field` names it",
        503: "not ready, overloaded, queue full, session limit or memory budget reached (see Retry-After)",
        504: "no result within request_timeout_s",
    }.items()
}


class RequestIdFilter(logging.Filter):
    """Puts the current request id on every log record (``%(request_id)s``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id_var.get()
        return True


def _count(scope: dict, status: int) -> None:
    service = getattr(scope["app"].state, "service", None) if "app" in scope else None
    if service is not None:
        route = scope.get("route")
        service.metrics.requests.labels(getattr(route, "name", None) or "unmatched", str(status)).inc()


class RequestIdMiddleware:
    """Pure ASGI: a request id (the client's ``X-Request-ID`` if sane, else new) on every reply;
    counts HTTP replies by route name and status."""

    def __init__(self, app: Any, replica_id: str = ""):
        self.app = app
        self.replica = (REPLICA_ID_HEADER.lower().encode(), replica_id.encode())

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        given = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1")
        rid = given if _REQUEST_ID.match(given) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        header = (REQUEST_ID_HEADER.lower().encode(), rid.encode())

        status: list[int] = []

        async def send_with_id(message: dict) -> None:
            if message["type"] == "http.response.start":
                status.append(message["status"])
            if message["type"] in ("http.response.start", "websocket.accept"):
                headers = list(message.get("headers") or [])
                if not any(k.lower() == header[0] for k, _ in headers):
                    headers.append(header)
                headers.append(self.replica)
                message = {**message, "headers": headers}
            await send(message)

        token = request_id_var.set(rid)
        try:
            await self.app(scope, receive, send_with_id)
        finally:
            request_id_var.reset(token)
            if scope["type"] == "http" and status:
                _count(scope, status[0])


# --------------------------------------------------------------------------- app


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Read the manifest (fail fast), then load and warm up the model in the background."""
    settings: Settings = app.state.settings
    manifest = Manifest.load(settings.model_dir, verify=False)
    service = PlanService(settings, manifest, clock=app.state.clock)
    app.state.service = service
    loader = asyncio.create_task(asyncio.to_thread(service.load), name="resworld-load")
    sweeper = asyncio.create_task(_sweep(service), name="resworld-sweep")
    try:
        yield
    finally:
        sweeper.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sweeper
        with contextlib.suppress(Exception):
            await loader
        await asyncio.to_thread(service.close)
        await service.aclose()


async def _sweep(service: PlanService) -> None:
    while True:
        await asyncio.sleep(service.settings.sweep_interval_s)
        evicted = service.store.evict_expired()
        if evicted:
            log.info("evicted %d idle sessions", evicted)
        try:
            written = await service.resync()
        except Exception:  # the sweeper must outlive any one failure
            log.exception("history store resync failed")
            continue
        if written:
            log.info("wrote %d sessions back to the history store", written)


def create_app(settings: Settings, clock: Callable[[], float] = time.monotonic) -> FastAPI:
    """A new app for ``settings``; nothing is shared with any other app.

    ``clock`` (monotonic seconds) drives session idle times and TTL eviction; tests
    pass their own to step time instead of sleeping.
    """
    app = FastAPI(
        title="ResWorld Serve",
        version=__version__,
        description="Stateful end-to-end driving planner (ResWorld) over onnxruntime. See docs/api.md.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.clock = clock
    app.add_middleware(RequestIdMiddleware, replica_id=settings.replica_name)
    _install_error_handlers(app)
    router = _router(settings)
    app.include_router(router)
    app.state.api_routes = list(router.routes)  # what Allow is computed from (an included router hides its routes)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _service(request: Request) -> PlanService:
    return request.app.state.service


def _auth_dependency(settings: Settings):
    key = settings.api_key.get_secret_value() if settings.api_key else None

    async def check(request: Request) -> None:  # async: a sync dependency costs a thread-pool hop per request
        if key is not None and not _authorized(request.headers.get("authorization"), key):
            raise Unauthorized()

    return check


def _authorized(header: str | None, key: str) -> bool:
    if not header or not header.lower().startswith("bearer "):
        return False
    return hmac.compare_digest(header[7:].strip().encode(), key.encode())


SessionPath = Annotated[
    str,
    Path(
        pattern=SESSION_ID_PATTERN,
        min_length=1,
        max_length=SESSION_ID_MAX_LENGTH,
        description="session id: 1 to 128 of `A-Za-z0-9_.:-`, not all dots",
    ),
]


def _router(settings: Settings) -> APIRouter:
    router = APIRouter()
    auth = [Depends(_auth_dependency(settings))]
    plan_body = {
        "requestBody": {
            "required": True,
            "content": {
                kind: {"schema": {"$ref": "#/components/schemas/PlanRequest"}}
                for kind in ("application/json", *MSGPACK_TYPES)
            },
        }
    }

    plan_model = plan_request_model(settings.max_frames_per_request)

    async def plan(request: Request) -> Response:
        arrival = time.perf_counter()
        service = _service(request)
        deadline = service.deadline_for(arrival)
        try:
            binary = _is_msgpack(request.headers.get("content-type"))
            declared = _declared_length(request, settings.max_body_bytes)
            with service.gate.admit(declared) as ticket:  # before the body is read: 503 at once when full
                body_deadline = min(deadline, arrival + settings.body_timeout_s)
                body = await _read_body(request, settings.max_body_bytes, ticket, body_deadline)
                req = await _parse_off_loop(plan_model, body, binary)
                frames = [(f.session_id, f, f"frames[{i}]") for i, f in enumerate(req.frames)]
                results = await service.plan(frames, req.all_modes, arrival, deadline)
                return _encode(PlanResponse(results=results), _wants_msgpack(request, binary))
        finally:
            service.metrics.latency.labels("plan").observe(time.perf_counter() - arrival)

    for path, name in (("/v1/plan", "plan"), ("/plan", "plan_alias")):
        router.add_api_route(
            path,
            plan,
            methods=["POST"],
            name=name,
            response_model=PlanResponse,
            responses=ERROR_RESPONSES,
            openapi_extra=plan_body,
            dependencies=auth,
            summary="Plan a batch of frames (JSON or msgpack body)",
        )

    @router.get("/v1/sessions/{session_id}", response_model=SessionInfo, responses=ERROR_RESPONSES, dependencies=auth)
    async def get_session(request: Request, session_id: SessionPath, digest: bool = Query(False)) -> SessionInfo:
        """History length, last timestamp, cached bytes of one session."""
        info = await _service(request).session_info(session_id, digest)
        if info is None:
            raise NotFound(f"no session {session_id!r}", "session_id", code="session_not_found")
        return info

    @router.delete("/v1/sessions/{session_id}", response_model=DeletedSession, responses=ERROR_RESPONSES, dependencies=auth)
    async def delete_session(request: Request, session_id: SessionPath) -> DeletedSession:
        """Drop a session and its cached history."""
        freed = await _service(request).delete_session(session_id)
        return DeletedSession(session_id=session_id, deleted=True, freed_bytes=freed)

    @router.get("/v1/model", response_model=ModelInfo, responses=ERROR_RESPONSES, dependencies=auth)
    async def model_info(request: Request) -> ModelInfo:
        """Manifest summary of the served model, including whether it is trained or random-init."""
        return _service(request).model_info()

    @router.get("/healthz", response_model=HealthStatus)
    async def healthz() -> HealthStatus:
        """Liveness: the process serves HTTP."""
        return HealthStatus()

    @router.get("/readyz", response_model=ReadyStatus, responses={503: {"model": ReadyStatus}})
    async def readyz(request: Request) -> Response:
        """Readiness: 200 once the model is loaded and warmed up, else 503."""
        status = _service(request).readiness()
        return JSONResponse(status.model_dump(), status_code=200 if status.ready else 503)

    @router.get("/metrics", response_class=Response)
    async def metrics(request: Request) -> Response:
        """Prometheus text exposition."""
        m = _service(request).metrics
        return Response(m.render(), media_type=m.content_type)

    @router.websocket("/v1/sessions/{session_id}/stream")
    async def stream(websocket: WebSocket, session_id: str) -> None:
        await _stream(websocket, session_id, settings)

    add_viewer_routes(router, settings, auth)  # /viewer, GET /v1/sessions, WS /v1/sessions/{id}/watch
    return router


# --------------------------------------------------------------------------- websocket


async def _stream(websocket: WebSocket, session_id: str, settings: Settings) -> None:
    """One frame per message (JSON text or msgpack binary), one reply per frame, in order.

    A bad message gets an error envelope and the stream goes on; the reply uses the
    message's encoding.
    """
    service: PlanService = websocket.app.state.service
    await websocket.accept()
    key = settings.api_key.get_secret_value() if settings.api_key else None
    fatal: ServiceError | None = None
    if key is not None and not _authorized(websocket.headers.get("authorization"), key):
        fatal = Unauthorized()
    elif not _valid_session_id(session_id):
        fatal = InvalidInput(f"session id must match {SESSION_ID_PATTERN}", "session_id", code="bad_session_id")
    if fatal is not None:
        service.metrics.failures.labels(fatal.code).inc()
        await websocket.send_text(json.dumps(fatal.envelope()))
        await websocket.close(code=1008)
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
        try:
            if len(data) > settings.max_body_bytes:
                raise PayloadTooLarge(f"message of {len(data)} bytes; the limit is {settings.max_body_bytes}")
            with service.gate.admit(len(data)):
                frame = await _parse_off_loop(StreamFrame, data, binary)
                if frame.session_id is not None and frame.session_id != session_id:
                    raise InvalidInput(
                        f"session_id {frame.session_id!r} differs from the stream's {session_id!r}", "session_id", code="session_mismatch"
                    )
                (result,) = await service.plan([(session_id, frame, "")], frame.all_modes, arrival)
            payload: dict[str, Any] | BaseModel = result
        except ServiceError as exc:
            status = str(exc.status)
            service.metrics.failures.labels(exc.code).inc()
            payload = exc.envelope()
        except Exception:
            log.exception("stream message failed")
            exc = InternalError()
            status = "500"
            service.metrics.failures.labels(exc.code).inc()
            payload = exc.envelope()
        service.metrics.requests.labels("stream", status).inc()
        service.metrics.latency.labels("stream").observe(time.perf_counter() - arrival)
        try:
            if binary:
                body = payload.model_dump() if isinstance(payload, BaseModel) else payload
                await websocket.send_bytes(msgpack.packb(body, use_bin_type=True))
            else:
                text = payload.model_dump_json() if isinstance(payload, BaseModel) else json.dumps(payload)
                await websocket.send_text(text)
        except (WebSocketDisconnect, RuntimeError):
            return


# --------------------------------------------------------------------------- bodies


def _declared_length(request: Request, limit: int) -> int:
    """The body size the headers declare (0 for a chunked body); 413 over ``limit`` before reading."""
    length = request.headers.get("content-length")
    if length is None:
        return 0
    if not length.isdigit():
        raise BadRequest(f"Content-Length {length!r} is not a byte count", "content-length", code="bad_content_length")
    if int(length) > limit:
        raise PayloadTooLarge(f"body of {length} bytes; the limit is {limit}")
    return int(length)


async def _read_body(request: Request, limit: int, ticket: Ticket, deadline: float) -> bytes:
    """The whole body, within ``limit`` bytes and by ``deadline`` (``time.perf_counter``).

    A body that stalls gets 408 ``body_timeout`` and its connection is closed; a client
    that goes away mid-body is recorded as ``client_disconnected`` (not an internal error).
    """
    chunks, size = [], 0
    try:
        async with asyncio.timeout(max(0.0, deadline - time.perf_counter())):
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    raise PayloadTooLarge(f"body over the limit of {limit} bytes")
                ticket.grow(size)
                chunks.append(chunk)
    except TimeoutError:
        raise ServiceError(
            f"the body did not arrive in time ({size} bytes received); the connection is closed",
            code="body_timeout",
            status=408,
            headers={"Connection": "close"},
        ) from None
    except ClientDisconnect:
        raise ServiceError("the client disconnected before its body arrived", code="client_disconnected", status=499) from None
    return b"".join(chunks)


def _is_msgpack(content_type: str | None) -> bool:
    """True for a msgpack body, False for JSON; 415 for anything else, a missing type included."""
    kind = (content_type or "").split(";")[0].strip().lower()
    if kind in MSGPACK_TYPES:
        return True
    if kind == "application/json" or kind.endswith("+json"):
        return False
    shown = repr(kind) if kind else "missing"
    raise UnsupportedMediaType(
        f"content type {shown}; send application/json or application/msgpack (also application/x-msgpack)", "content-type"
    )


def _wants_msgpack(request: Request, binary: bool) -> bool:
    accept = (request.headers.get("accept") or "").lower()
    if any(t in accept for t in MSGPACK_TYPES):
        return True
    if "application/json" in accept:
        return False
    return binary


async def _parse_off_loop(model: type[BaseModel], body: bytes, binary: bool) -> Any:
    """:func:`_parse`, on a worker thread for a large body so the event loop keeps serving."""
    if len(body) > PARSE_OFF_LOOP_BYTES:
        return await asyncio.to_thread(_parse, model, body, binary)
    return _parse(model, body, binary)


def _parse(model: type[BaseModel], body: bytes, binary: bool) -> Any:
    """Parse ``body`` into ``model``; 400 if it is not JSON/msgpack at all, 422 naming the field otherwise."""
    if binary:
        try:
            data = msgpack.unpackb(body, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types
            raise BadRequest(f"body is not valid msgpack: {type(exc).__name__}: {exc}", code="bad_msgpack") from None
        try:
            return model.model_validate(data)
        except ValidationError as exc:
            raise _invalid(exc) from None
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        first = exc.errors(include_url=False, include_input=False)[0]
        if first["type"] == "json_invalid":
            raise BadRequest(f"body is not valid JSON: {first['msg']}", code="bad_json") from None
        raise _invalid(exc) from None


def _invalid(exc: ValidationError) -> ServiceError:
    """A validation error as a client error; a frame list over the limit is 413, not 422."""
    first = exc.errors(include_url=False, include_input=False)[0]
    if first["type"] == "too_long" and tuple(first["loc"]) == ("frames",):
        limit = (first.get("ctx") or {}).get("max_length")
        return PayloadTooLarge(f"more than {limit} frames in one request", "frames", code="too_many_frames")
    return from_validation_error(exc)


def _encode(reply: BaseModel, binary: bool) -> Response:
    if binary:
        return Response(msgpack.packb(reply.model_dump(), use_bin_type=True), media_type="application/msgpack")
    return Response(reply.model_dump_json(), media_type="application/json")


def _valid_session_id(session_id: str) -> bool:
    return len(session_id) <= SESSION_ID_MAX_LENGTH and _SESSION_ID.match(session_id) is not None


# --------------------------------------------------------------------------- errors


def _install_error_handlers(app: FastAPI) -> None:
    def reply(request: Request, exc: ServiceError) -> JSONResponse:
        service = getattr(request.app.state, "service", None)
        if service is not None:
            service.metrics.failures.labels(exc.code).inc()
        if exc.status >= 500:
            log.warning("%s %s -> %d %s: %s", request.method, request.url.path, exc.status, exc.code, exc.message)
        return JSONResponse(exc.envelope(), status_code=exc.status, headers=exc.headers)

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return reply(request, exc)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        err = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        loc = [p for p in err.get("loc", ()) if p not in ("path", "query", "header", "body")]
        path = field_path(loc) or None
        named = [p for p in loc if isinstance(p, str)]
        code = next((FIELD_CODES[p] for p in reversed(named) if p in FIELD_CODES), "invalid_field")
        return reply(request, InvalidInput(f"{path or 'request'}: {err.get('msg')}", path, code=code))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            # one path may have several routes (GET and DELETE /v1/sessions/{id}): Allow lists them all
            allowed = _allowed_methods(request)
            headers["Allow"] = ", ".join(allowed)
            if request.method == "OPTIONS":
                return Response(status_code=204, headers={**headers, "Allow": ", ".join(allowed + ["OPTIONS"])})
        codes = {404: "not_found", 405: "method_not_allowed"}
        err = ServiceError(str(exc.detail), code=codes.get(exc.status_code, "http_error"), status=exc.status_code)
        err.headers = headers
        return reply(request, err)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        response = reply(request, InternalError())
        response.headers[REQUEST_ID_HEADER] = getattr(request.state, "request_id", "-")
        return response


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app answers at this request's path."""
    methods: set[str] = set()
    scope = {**request.scope, "method": "GET", "type": "http"}

    for route in [*request.app.router.routes, *request.app.state.api_routes]:
        if getattr(route, "methods", None) and route.matches(scope)[0] != Match.NONE:
            methods.update(route.methods)
    return sorted(methods)


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus the request models that routes parse themselves (JSON or msgpack)."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for model in (plan_request_model(app.state.settings.max_frames_per_request), StreamFrame):
        part = model.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, sub in part.pop("$defs", {}).items():
            components.setdefault(name, sub)
        components[model.__name__] = part
    app.openapi_schema = schema
    return schema
