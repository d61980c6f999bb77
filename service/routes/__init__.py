"""The service's routes, one router per feature; :func:`api_router` puts them together.

* :mod:`service.routes.plan`: ``POST /v1/plan`` (and ``/plan``);
* :mod:`service.routes.sessions`: ``GET /v1/sessions``, ``GET``/``DELETE /v1/sessions/{id}``;
* :mod:`service.routes.stream`: the websockets, ``/stream`` and ``/watch``;
* :mod:`service.routes.ops`: ``/healthz``, ``/readyz``, ``/metrics``, ``/v1/model``;
* :mod:`service.viewer`: the viewer page and its static files.

Routes are thin: they read the request, call :class:`service.planner.PlanService`
(on ``app.state.service``) and encode the reply; each declares the error responses it
can give.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends

from service.auth import auth_dependency
from service.routes.ops import ops_router
from service.routes.plan import plan_router
from service.routes.sessions import sessions_router
from service.routes.stream import stream_router
from service.settings import Settings
from service.viewer import viewer_router


def api_routers(settings: Settings) -> list[APIRouter]:
    """Every router of the service for ``settings`` (its api key, its frame limit), in matching order."""
    auth = [Depends(auth_dependency(settings))]
    return [plan_router(settings, auth), sessions_router(auth), ops_router(auth), stream_router(settings), viewer_router()]


__all__ = ["api_routers"]
