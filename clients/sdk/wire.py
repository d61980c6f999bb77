"""Wire encodings shared by the HTTP and websocket clients, and the client's errors.

Bodies are the service's own pydantic models (``service.schemas``) in one of two
encodings, chosen per client:

* ``json``: ``model_dump_json`` (``bytes`` fields as base64), ``application/json``;
* ``msgpack``: ``msgpack.packb(model_dump())`` (``bytes`` fields as msgpack bin),
  ``application/msgpack``; replies come back in msgpack too.

Every failure the service reports arrives in its one error envelope
``{"error": {"code", "message", "field"}}`` and is raised here as :class:`APIError`.
"""

from __future__ import annotations

import email.utils
import json
import time
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import msgpack
from pydantic import BaseModel

Encoding = Literal["json", "msgpack"]
ENCODINGS: tuple[str, ...] = ("json", "msgpack")
JSON_TYPE = "application/json"
MSGPACK_TYPE = "application/msgpack"
M = TypeVar("M", bound=BaseModel)


class ResWorldError(Exception):
    """Base of the errors this SDK raises itself (transport errors stay httpx/websockets ones)."""


class APIError(ResWorldError):
    """The service answered with an error envelope.

    ``status`` is the HTTP status (``None`` on a websocket, where errors come as
    messages); ``code`` the service's stable error code (``docs/api.md``); ``field``
    the offending request field; ``retry_after_s`` the parsed ``Retry-After``.
    """

    def __init__(
        self,
        status: int | None,
        code: str,
        message: str,
        field: str | None = None,
        request_id: str | None = None,
        retry_after_s: float | None = None,
    ):
        where = f" ({field})" if field else ""
        super().__init__(f"{status or 'stream'} {code}: {message}{where}")
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.request_id = request_id
        self.retry_after_s = retry_after_s

    @property
    def kind(self) -> str:
        """A short label for counting failures: ``"503:queue_full"``, ``"ws:out_of_order"``."""
        return f"{self.status if self.status is not None else 'ws'}:{self.code}"


def check_encoding(encoding: str) -> str:
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    return encoding


def content_type(encoding: str) -> str:
    return MSGPACK_TYPE if check_encoding(encoding) == "msgpack" else JSON_TYPE


def encode(model: BaseModel, encoding: str) -> bytes:
    """A request model as a body in ``encoding`` (unset optional fields left out)."""
    if check_encoding(encoding) == "msgpack":
        return msgpack.packb(model.model_dump(exclude_none=True), use_bin_type=True)
    return model.model_dump_json(exclude_none=True).encode()


def decode(data: bytes | str, model: type[M], binary: bool) -> M:
    """A reply body into ``model``."""
    if binary:
        return model.model_validate(msgpack.unpackb(data, raw=False))
    return model.model_validate_json(data)


def error_from_payload(payload: Any, status: int | None, request_id: str | None = None, retry_after_s: float | None = None) -> APIError | None:
    """The :class:`APIError` an error envelope describes, None if ``payload`` is no envelope."""
    if not isinstance(payload, dict) or not isinstance(payload.get("error"), dict):
        return None
    err = payload["error"]
    return APIError(status, str(err.get("code", "unknown")), str(err.get("message", "")), err.get("field"), request_id, retry_after_s)


def error_from_body(body: bytes, content_type_header: str | None, status: int, request_id: str | None, retry_after_s: float | None) -> APIError:
    """An HTTP error reply as an :class:`APIError`, whatever its body."""
    payload: Any = None
    try:
        if content_type_header and "msgpack" in content_type_header:
            payload = msgpack.unpackb(body, raw=False)
        else:
            payload = json.loads(body or b"null")
    except Exception:  # an error reply that is not an envelope (a proxy's HTML page, say)
        payload = None
    err = error_from_payload(payload, status, request_id, retry_after_s)
    if err is None:
        text = body[:200].decode("utf-8", "replace") if body else ""
        err = APIError(status, f"http_{status}", text or "error reply without an error envelope", None, request_id, retry_after_s)
    return err


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """``Retry-After`` (delta seconds or an HTTP date) in seconds, None if absent or unreadable."""
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


@dataclass(frozen=True)
class RetryPolicy:
    """Bounded retries of requests the service refused with a retryable status (503).

    Waits ``Retry-After`` when the reply carries one, else ``backoff_s * 2**attempt``;
    each wait is capped at ``max_wait_s`` and all waits of one call together at
    ``max_total_wait_s``. A 503 means the service changed nothing (not ready, queue
    full, session limit), so a retried plan is safe. ``max_retries=0`` disables it.
    """

    max_retries: int = 3
    backoff_s: float = 0.25
    max_wait_s: float = 10.0
    max_total_wait_s: float = 30.0
    statuses: tuple[int, ...] = (503,)

    def wait_s(self, attempt: int, status: int, retry_after_s: float | None, waited_s: float) -> float | None:
        """Seconds to wait before retry ``attempt + 1`` (0-based ``attempt``), None to give up."""
        if status not in self.statuses or attempt >= self.max_retries:
            return None
        wait = retry_after_s if retry_after_s is not None else self.backoff_s * (2**attempt)
        wait = min(max(0.0, wait), self.max_wait_s)
        if waited_s + wait > self.max_total_wait_s:
            return None
        return wait


NO_RETRY = RetryPolicy(max_retries=0)
