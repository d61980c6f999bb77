"""What operators and load balancers ask: ``/healthz``, ``/readyz``, ``/metrics``, ``/v1/model``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from service.routes.common import error_responses, plan_service
from service.schemas import HealthStatus, ModelInfo, ReadyStatus


def ops_router(auth: list[Any]) -> APIRouter:
    """The operational routes; only ``/v1/model`` wants the api key (probes and scrapers carry none)."""
    router = APIRouter()

    @router.get("/v1/model", response_model=ModelInfo, responses=error_responses(401), dependencies=auth)
    async def model_info(request: Request) -> ModelInfo:
        """Manifest summary of the served model, including whether it is trained or random-init."""
        return plan_service(request).model_info()

    @router.get("/healthz", response_model=HealthStatus)
    async def healthz() -> HealthStatus:
        """Liveness: the process serves HTTP."""
        return HealthStatus()

    @router.get("/readyz", response_model=ReadyStatus, responses={503: {"model": ReadyStatus, "description": "not ready yet"}})
    async def readyz(request: Request) -> Response:
        """Readiness: 200 once the model is loaded and warmed up, else 503."""
        status = plan_service(request).readiness()
        return JSONResponse(status.model_dump(), status_code=200 if status.ready else 503)

    @router.get("/metrics", response_class=Response)
    async def metrics(request: Request) -> Response:
        """Prometheus text exposition."""
        m = plan_service(request).metrics
        return Response(m.render(), media_type=m.content_type)

    return router
