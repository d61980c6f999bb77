"""The viewer page: ``GET /viewer`` and its static files.

``viewer_router()`` holds ``GET /viewer`` (``?session_id=ID`` follows one
session; ``&token=KEY`` when the service has an api key) and
``GET /viewer/static/{name}``: the page, shipped with the package, no build step,
nothing loaded from elsewhere. What the page reads lives with the other routes:
``GET /v1/sessions`` (:mod:`service.routes.sessions`) and the watch websocket
(:mod:`service.routes.stream`).

See ``docs/viewer.md`` (the page) and ``docs/api.md`` (the endpoints).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import Response

from service.errors import NotFound

STATIC = Path(__file__).resolve().parent / "static"
MEDIA_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8"}
# what the page may load: its own three files, nothing else under static/
STATIC_FILES = ("index.html", "viewer.js", "viewer.css")
# CSP: the page talks only to this origin; thumbnails arrive as data: URLs
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self' ws: wss:; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


def _file(name: str) -> Response:
    if name not in STATIC_FILES:
        raise NotFound(f"no viewer file {name!r}", "name")
    path = STATIC / name
    return Response(
        path.read_bytes(),
        media_type=MEDIA_TYPES[path.suffix],
        headers={"Cache-Control": "no-cache", "Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff"},
    )


def viewer_router() -> APIRouter:
    """The page and its static files (no key: the page holds no data)."""
    router = APIRouter()

    @router.get("/viewer", response_class=Response, include_in_schema=False)
    async def viewer_page() -> Response:
        # the page holds no data; it reads ?session_id and ?token itself
        return _file("index.html")

    @router.get("/viewer/static/{name}", response_class=Response, include_in_schema=False)
    async def viewer_file(name: str) -> Response:
        return _file(name)

    return router


__all__ = ["viewer_router"]
