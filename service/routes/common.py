"""What every router shares: the service handle, the session path parameter, error docs."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path, Request
from pydantic import AfterValidator

from service.planner import PlanService
from service.schemas import SESSION_ID_SCHEMA, SESSION_ID_TEXT, ErrorResponse, check_session_id

# what each status means, for the OpenAPI error responses a route declares (``docs/api.md``, "Errors")
ERROR_TEXT: dict[int, str] = {
    400: "unparsable body (bad_json, bad_msgpack) or Content-Length (bad_content_length)",
    401: "missing or wrong bearer token (unauthorized)",
    404: "unknown session (session_not_found)",
    408: "the body did not arrive within body_timeout_s (body_timeout); the connection is closed",
    409: "out-of-order or duplicate timestamp, or another replica committed the session first (session_conflict)",
    413: "body, image or frame count over the limit",
    415: "unsupported content type",
    422: "a field is invalid or the model's output is not finite; `field` names it",
    500: "inference failed for this frame (internal); see the server log for the request id",
    503: "not ready, overloaded, queue full, session limit, memory budget, or the history store is unreachable "
    "(store_unavailable); see Retry-After",
    504: "no result within request_timeout_s (decode_timeout, session_busy, timeout)",
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI ``responses`` of a route that can answer ``statuses`` (each in the error envelope)."""
    return {status: {"model": ErrorResponse, "description": ERROR_TEXT[status]} for status in statuses}


def plan_service(request: Request) -> PlanService:
    """The app's :class:`PlanService` (built in ``lifespan``)."""
    return request.app.state.service


SessionPath = Annotated[
    str,
    AfterValidator(check_session_id),
    Path(description=SESSION_ID_TEXT, json_schema_extra=SESSION_ID_SCHEMA),
]
