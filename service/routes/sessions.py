"""``GET /v1/sessions`` (this replica's live sessions), ``GET`` and ``DELETE /v1/sessions/{id}``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query, Request

from service.errors import NotFound
from service.routes.common import SessionPath, error_responses, plan_service
from service.schemas import DeletedSession, SessionInfo, SessionList


def sessions_router(auth: list[Any]) -> APIRouter:
    """The session routes; ``auth`` are the API's auth dependencies."""
    router = APIRouter()

    @router.get("/v1/sessions", response_model=SessionList, responses=error_responses(401), dependencies=auth)
    async def list_sessions(request: Request) -> SessionList:
        """The live sessions, newest timestamp and watchers of each: with a shared history store every
        replica's (``scope: fleet``), else this replica's hot copies (``scope: replica``)."""
        return await plan_service(request).list_sessions()

    @router.get("/v1/sessions/{session_id}", response_model=SessionInfo, responses=error_responses(401, 404, 422), dependencies=auth)
    async def get_session(request: Request, session_id: SessionPath, digest: bool = Query(False)) -> SessionInfo:
        """History length, last timestamp, cached bytes of one session."""
        info = await plan_service(request).session_info(session_id, digest)
        if info is None:
            raise NotFound(f"no session {session_id!r}", "session_id", code="session_not_found")
        return info

    @router.delete(
        "/v1/sessions/{session_id}",
        response_model=DeletedSession,
        responses=error_responses(401, 404, 422, 503, 504),
        dependencies=auth,
    )
    async def delete_session(request: Request, session_id: SessionPath) -> DeletedSession:
        """Drop a session and its cached history, in the shared history store first (a tombstone there
        tells every replica), then here; 503 ``store_unavailable`` with the store unreachable, and then
        nothing is dropped."""
        freed = await plan_service(request).delete_session(session_id)
        return DeletedSession(session_id=session_id, deleted=True, freed_bytes=freed)

    return router
