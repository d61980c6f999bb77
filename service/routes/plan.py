"""``POST /v1/plan`` (and its alias ``POST /plan``): a batch of frames in, their plans out."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response

from service.body import MSGPACK_TYPES, declared_length, encode, is_msgpack, parse_off_loop, read_body, wants_msgpack
from service.routes.common import error_responses, plan_service
from service.schemas import PlanResponse, plan_request_model
from service.settings import Settings

# the body is parsed by the route (JSON or msgpack), so its schema is declared here
PLAN_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            kind: {"schema": {"$ref": "#/components/schemas/PlanRequest"}} for kind in ("application/json", *MSGPACK_TYPES)
        },
    }
}
PLAN_ERRORS = error_responses(400, 401, 408, 409, 413, 415, 422, 500, 503, 504)


def plan_router(settings: Settings, auth: list[Any]) -> APIRouter:
    """The plan routes; ``auth`` are the API's auth dependencies."""
    router = APIRouter()
    plan_model = plan_request_model(settings.max_frames_per_request)

    async def plan(request: Request) -> Response:
        arrival = time.perf_counter()
        service = plan_service(request)
        deadline = service.deadline_for(arrival)
        try:
            binary = is_msgpack(request.headers.get("content-type"))
            declared = declared_length(request, settings.max_body_bytes)
            client = request.client.host if request.client else None
            with service.gate.admit(declared, client) as ticket:  # before the body is read: 503 at once when full
                body_deadline = min(deadline, arrival + settings.body_timeout_s)
                body = await read_body(
                    request, settings.max_body_bytes, ticket, body_deadline,
                    min_rate_bytes_s=settings.min_body_rate_bytes_s, grace_s=settings.body_rate_grace_s,
                )
                req = await parse_off_loop(plan_model, body, binary, settings.inline_parse_max_bytes_msgpack)
                frames = [(f.session_id, f, f"frames[{i}]") for i, f in enumerate(req.frames)]
                results = await service.plan(frames, req.all_modes, arrival, deadline)
                return encode(PlanResponse(results=results), wants_msgpack(request, binary))
        finally:
            service.metrics.latency.labels("plan").observe(time.perf_counter() - arrival)

    for path, name in (("/v1/plan", "plan"), ("/plan", "plan_alias")):
        router.add_api_route(
            path,
            plan,
            methods=["POST"],
            name=name,
            response_model=PlanResponse,
            responses=PLAN_ERRORS,
            openapi_extra=PLAN_BODY,
            dependencies=auth,
            summary="Plan a batch of frames (JSON or msgpack body)",
        )
    return router
