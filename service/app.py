"""The service's app: ``create_app(settings)``, its ``lifespan`` and its middleware.

The routes live in :mod:`service.routes` (one router per feature), body reading and
parsing in :mod:`service.body`, the exception handlers in :mod:`service.handlers`,
the serving logic in :class:`service.planner.PlanService`. Long-lived objects are
built in :func:`lifespan` and kept on ``app.state.service``; the model loads and warms
up in the background, and ``/readyz`` turns ready only after that.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import logging
import re
import time
import uuid
from typing import Any, AsyncIterator, Callable

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from resworld import __version__
from resworld_runtime.manifest import Manifest
from service.handlers import REQUEST_ID_HEADER, install_error_handlers, internal_error
from service.loading import open_engine, warm_up
from service.planner import PlanService
from service.routes import api_routers
from service.schemas import StreamFrame, plan_request_model
from service.settings import Settings

log = logging.getLogger("resworld.service")

REPLICA_ID_HEADER = "X-Replica-Id"
_REQUEST_ID = re.compile(r"[A-Za-z0-9_.:-]{1,128}\Z")
request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("resworld_request_id", default="-")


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
    """Pure ASGI: a request id (the client's ``X-Request-ID`` if sane, else new) and this
    replica's ``X-Replica-Id`` on every reply; counts HTTP replies by route name and status."""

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
        except Exception as exc:
            if scope["type"] != "http":
                raise
            # answered here, inside the request's context: logged once with its request id,
            # sent with this replica's headers, and not re-raised, so the server neither logs
            # it again nor closes a kept-alive connection over a reply that completed
            await internal_error(scope, receive, send_with_id, exc, started=bool(status))
        finally:
            request_id_var.reset(token)
            if scope["type"] == "http" and status:
                _count(scope, status[0])


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Read the manifest (fail fast), then load and warm up the model in the background."""
    settings: Settings = app.state.settings
    manifest = Manifest.load(settings.model_dir, verify=False)
    service = PlanService(settings, manifest, clock=app.state.clock)
    app.state.service = service
    loader = asyncio.create_task(_load(service), name="resworld-load")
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


async def _load(service: PlanService) -> None:
    """Build the engine from the manifest off the event loop, warm it up, attach it to ``service``."""
    try:
        engine = await asyncio.to_thread(open_engine, service.settings, service.manifest, service.on_batch)
        service.warming_up()
        await asyncio.to_thread(warm_up, service.settings, engine)
    except Exception as exc:
        log.exception("model load failed")
        service.failed(exc)
        return
    service.attach(engine)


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
    install_error_handlers(app)
    app.state.api_routes = []  # what Allow is computed from: an included router hides its routes from the app's list
    for router in api_routers(settings):
        app.include_router(router)
        app.state.api_routes.extend(router.routes)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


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
