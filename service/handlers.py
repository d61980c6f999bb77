"""The app's exception handlers: every failure leaves in the one error envelope.

:class:`service.errors.ServiceError` s as they are; FastAPI's parameter validation as
422 naming the parameter; Starlette's 404/405 (with an ``Allow`` that lists every
method of the path, and ``OPTIONS`` answered); anything else as 500 ``internal``
without a traceback. Each is counted by reason in ``resworld_failures_total``.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from service.errors import InternalError, InvalidInput, ServiceError, field_path
from service.validation import FIELD_CODES

log = logging.getLogger("resworld.service")

REQUEST_ID_HEADER = "X-Request-ID"


def _reply(request: Request, exc: ServiceError) -> JSONResponse:
    service = getattr(request.app.state, "service", None)
    if service is not None:
        service.metrics.failures.labels(exc.code).inc()
    if exc.status >= 500:
        log.warning("%s %s -> %d %s: %s", request.method, request.url.path, exc.status, exc.code, exc.message)
    return JSONResponse(exc.envelope(), status_code=exc.status, headers=exc.headers)


async def service_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ServiceError), "registered for ServiceError"
    return _reply(request, exc)


async def validation_error(request: Request, exc: Exception) -> Response:
    """A path or query parameter FastAPI refused, as 422 naming it (bodies are parsed by the routes)."""
    assert isinstance(exc, RequestValidationError), "registered for RequestValidationError"
    err = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
    loc = [p for p in err.get("loc", ()) if p not in ("path", "query", "header", "body")]
    path = field_path(loc) or None
    named = [p for p in loc if isinstance(p, str)]
    code = next((FIELD_CODES[p] for p in reversed(named) if p in FIELD_CODES), "invalid_field")
    return _reply(request, InvalidInput(f"{path or 'request'}: {err.get('msg')}", path, code=code))


async def http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException), "registered for HTTPException"
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        # one path may have several routes (GET and DELETE /v1/sessions/{id}): Allow lists them all
        allowed = allowed_methods(request)
        headers["Allow"] = ", ".join(allowed)
        if request.method == "OPTIONS":
            return Response(status_code=204, headers={**headers, "Allow": ", ".join(allowed + ["OPTIONS"])})
    codes = {404: "not_found", 405: "method_not_allowed"}
    err = ServiceError(str(exc.detail), code=codes.get(exc.status_code, "http_error"), status=exc.status_code, headers=headers)
    return _reply(request, err)


async def unexpected(request: Request, exc: Exception) -> Response:
    """The last resort (Starlette's outermost layer): what escaped the request-id middleware."""
    log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    response = _reply(request, InternalError())
    # this handler answers outside the middleware's send wrapper, so it sets the id itself
    response.headers[REQUEST_ID_HEADER] = getattr(request.state, "request_id", "-")
    return response


async def internal_error(scope: dict, receive: Any, send: Any, exc: Exception, started: bool) -> None:
    """An exception no handler took, answered by the request-id middleware as 500 ``internal``.

    One log line with the traceback (the caller's context carries the request id). A reply
    already begun cannot turn into a 500: it is left unfinished, and the server closes
    that one connection.
    """
    request = Request(scope, receive)
    if started:
        log.error("error on %s %s after the reply began", request.method, request.url.path, exc_info=exc)
        return
    log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    await _reply(request, InternalError())(scope, receive, send)


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers above on ``app``."""
    app.add_exception_handler(ServiceError, service_error)
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(Exception, unexpected)


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app answers at this request's path."""
    methods: set[str] = set()
    scope = {**request.scope, "method": "GET", "type": "http"}
    for route in [*request.app.router.routes, *request.app.state.api_routes]:
        if getattr(route, "methods", None) and route.matches(scope)[0] != Match.NONE:
            methods.update(route.methods)
    return sorted(methods)
