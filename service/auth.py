"""The one bearer-token check, for HTTP routes and websockets alike.

With ``api_key`` set, every API route and websocket wants ``Authorization: Bearer KEY``.
A browser cannot set headers on a websocket, so the websockets also take the key as a
``token`` query parameter (the viewer page passes it on). The comparison is
constant-time (``hmac.compare_digest``), wherever the token came from.
"""

from __future__ import annotations

import hmac
from typing import Awaitable, Callable

from fastapi import Request
from starlette.datastructures import Headers, QueryParams

from service.errors import Unauthorized
from service.settings import Settings


def api_key(settings: Settings) -> str | None:
    """The configured key in clear, or ``None`` when the service is open."""
    return settings.api_key.get_secret_value() if settings.api_key else None


def bearer_token(headers: Headers, query: QueryParams | None = None) -> str | None:
    """The token a request carries: the ``Authorization: Bearer`` header, else (``query`` given) ``?token=``."""
    header = headers.get("authorization") or ""
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    return None if query is None else query.get("token")


def authorized(key: str | None, token: str | None) -> bool:
    """True when no key is configured, or ``token`` is the key."""
    if key is None:
        return True
    return token is not None and hmac.compare_digest(token.encode(), key.encode())


def auth_dependency(settings: Settings) -> Callable[[Request], Awaitable[None]]:
    """A route dependency that answers 401 ``unauthorized`` unless the request carries the key."""
    key = api_key(settings)

    async def check(request: Request) -> None:  # async: a sync dependency costs a thread-pool hop per request
        if not authorized(key, bearer_token(request.headers)):
            raise Unauthorized()

    return check


def websocket_authorized(key: str | None, headers: Headers, query: QueryParams) -> bool:
    """The websocket form of the check: the header, or the ``token`` query parameter."""
    return authorized(key, bearer_token(headers, query))


__all__ = ["api_key", "auth_dependency", "authorized", "bearer_token", "websocket_authorized"]
