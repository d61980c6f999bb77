"""Typed service errors and the one error envelope every failure is sent in.

``{"error": {"code": "wrong_image_size", "message": "...", "field": "frames[0].cameras.CAM_FRONT.image"}}``

``code`` is a stable machine-readable string (``docs/api.md`` lists them all),
``message`` is for people, ``field`` names the offending request field (``null``
when the error is not about one field). No error carries a traceback.
"""

from __future__ import annotations

from typing import Any, Sequence


class ServiceError(Exception):
    """Base of every error a client may see. Subclasses fix ``status`` and ``code``."""

    status: int = 400
    code: str = "bad_request"

    def __init__(
        self,
        message: str,
        field: str | None = None,
        *,
        code: str | None = None,
        status: int | None = None,
        headers: dict[str, str] | None = None,
    ):
        super().__init__(message)
        self.message = message
        self.field = field
        if code is not None:
            self.code = code
        if status is not None:
            self.status = status
        self.headers = dict(headers or {})

    def envelope(self) -> dict[str, Any]:
        return error_envelope(self.code, self.message, self.field)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.code!r}, {self.message!r}, field={self.field!r})"


class BadRequest(ServiceError):
    """The body cannot be parsed at all (bad JSON, bad msgpack)."""

    status = 400
    code = "bad_request"


class Unauthorized(ServiceError):
    status = 401
    code = "unauthorized"

    def __init__(self, message: str = "missing or wrong bearer token"):
        super().__init__(message, headers={"WWW-Authenticate": "Bearer"})


class NotFound(ServiceError):
    status = 404
    code = "not_found"


class Conflict(ServiceError):
    """The frame contradicts the session's state (out-of-order or duplicate timestamp)."""

    status = 409
    code = "out_of_order"


class PayloadTooLarge(ServiceError):
    status = 413
    code = "payload_too_large"


class UnsupportedMediaType(ServiceError):
    status = 415
    code = "unsupported_media_type"


class InvalidInput(ServiceError):
    """The body parses but a field is wrong (shape, range, image, pose, calibration)."""

    status = 422
    code = "invalid_field"


class Unavailable(ServiceError):
    """Overload or not ready: try again later (503 + Retry-After)."""

    status = 503
    code = "unavailable"

    def __init__(self, message: str, *, code: str | None = None, retry_after_s: int = 1):
        super().__init__(message, code=code, headers={"Retry-After": str(int(retry_after_s))})


class Timeout(ServiceError):
    status = 504
    code = "timeout"


class InternalError(ServiceError):
    status = 500
    code = "internal"

    def __init__(self, message: str = "internal error; see the server log for this request id"):
        super().__init__(message)


def error_envelope(code: str, message: str, field: str | None = None) -> dict[str, Any]:
    return {"error": {"code": code, "message": message, "field": field}}


def field_path(loc: Sequence[str | int]) -> str:
    """Pydantic's ``loc`` tuple as a dotted path: ``frames[0].cameras.CAM_FRONT.image``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out
