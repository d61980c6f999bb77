"""Request bodies in and replies out: size limits, deadlines, JSON or msgpack, parsing.

The routes call these in order: :func:`is_msgpack` (415 for an unknown type),
:func:`declared_length` (413 before a byte is read), :func:`read_body` (the limit and
the deadline while it arrives), :func:`parse_off_loop` (400 for a body that is not
JSON/msgpack at all or names a key twice, 422 naming the field otherwise), :func:`encode` (the reply in
the encoding the client asked for).
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import msgpack
from fastapi import Request
from fastapi.responses import Response
from pydantic import BaseModel, ValidationError
from starlette.requests import ClientDisconnect

from service.errors import BadRequest, PayloadTooLarge, ServiceError, UnsupportedMediaType
from service.limits import Ticket
from service.validation import from_validation_error

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
PARSE_OFF_LOOP_BYTES = 256 * 1024  # larger bodies are parsed on a worker thread, not the event loop


def declared_length(request: Request, limit: int) -> int:
    """The body size the headers declare (0 for a chunked body); 413 over ``limit`` before reading."""
    length = request.headers.get("content-length")
    if length is None:
        return 0
    if not length.isdigit():
        raise BadRequest(f"Content-Length {length!r} is not a byte count", "content-length", code="bad_content_length")
    if int(length) > limit:
        raise PayloadTooLarge(f"body of {length} bytes; the limit is {limit}")
    return int(length)


async def read_body(
    request: Request, limit: int, ticket: Ticket, deadline: float, *, min_rate_bytes_s: float = 0.0, grace_s: float = 0.0
) -> bytes:
    """The whole body, within ``limit`` bytes and by ``deadline`` (``time.perf_counter``).

    With ``min_rate_bytes_s`` the body must also keep pace: ``t`` seconds after reading
    began at least ``(t - grace_s) * min_rate_bytes_s`` bytes have arrived. A body that
    stalls or trickles gets 408 ``body_timeout`` and its connection is closed, so a
    trickling client frees its in-flight slot about ``grace_s`` after it stops keeping
    pace instead of holding it to the deadline. A client that goes away mid-body is
    recorded as ``client_disconnected`` (not an internal error).
    """
    chunks, size = [], 0
    start = time.perf_counter()
    stream = request.stream().__aiter__()
    due = deadline
    try:
        while True:
            due = deadline
            if min_rate_bytes_s > 0:  # the next chunk is due when the bytes so far stop covering the rate
                due = min(deadline, start + grace_s + size / min_rate_bytes_s)
            async with asyncio.timeout(max(0.0, due - time.perf_counter())):
                chunk = await anext(stream, None)
            if chunk is None:
                break
            size += len(chunk)
            if size > limit:
                raise PayloadTooLarge(f"body over the limit of {limit} bytes")
            ticket.grow(size)
            chunks.append(chunk)
        ticket.received()
    except TimeoutError:
        pace = f"arrived slower than {min_rate_bytes_s:g} bytes/s" if due < deadline else "did not arrive in time"
        raise ServiceError(
            f"the body {pace} ({size} bytes received); the connection is closed",
            code="body_timeout",
            status=408,
            headers={"Connection": "close"},
        ) from None
    except ClientDisconnect:
        raise ServiceError("the client disconnected before its body arrived", code="client_disconnected", status=499) from None
    return b"".join(chunks)


def is_msgpack(content_type: str | None) -> bool:
    """True for a msgpack body, False for JSON; 415 for anything else, a missing type included."""
    kind = (content_type or "").split(";")[0].strip().lower()
    if kind in MSGPACK_TYPES:
        return True
    if kind == "application/json" or kind.endswith("+json"):
        return False
    shown = repr(kind) if kind else "missing"
    raise UnsupportedMediaType(
        f"content type {shown}; send application/json or application/msgpack (also application/x-msgpack)", "content-type"
    )


def wants_msgpack(request: Request, binary: bool) -> bool:
    """The reply's encoding: what ``Accept`` asks for, else the body's own."""
    accept = (request.headers.get("accept") or "").lower()
    if any(t in accept for t in MSGPACK_TYPES):
        return True
    if "application/json" in accept:
        return False
    return binary


async def parse_off_loop(model: type[BaseModel], body: bytes, binary: bool, msgpack_inline_bytes: int = PARSE_OFF_LOOP_BYTES) -> Any:
    """:func:`parse`, on a worker thread for a large body so the event loop keeps serving.

    Large is :data:`PARSE_OFF_LOOP_BYTES` for JSON (its base64 images are decoded while
    it is parsed) and ``msgpack_inline_bytes`` for msgpack, whose binary images are only
    copied (``Settings.inline_parse_max_bytes_msgpack``).
    """
    if len(body) > (msgpack_inline_bytes if binary else PARSE_OFF_LOOP_BYTES):
        return await asyncio.to_thread(parse, model, body, binary)
    return parse(model, body, binary)


class DuplicateKey(ValueError):
    """A JSON object or msgpack map that names one key twice."""

    def __init__(self, key: object):
        super().__init__(f"duplicate key {key!r}")
        self.key = key


def _unique_pairs(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    """``object_pairs_hook``: the map as a dict, refusing a key given twice.

    Parsers keep the last of two equal keys, so two readers of one body (a proxy that
    logs the first ``command``, the service that plans the last) could disagree on it.
    """
    out: dict[Any, Any] = {}
    for key, value in pairs:
        if key in out:
            raise DuplicateKey(key)
        out[key] = value
    return out


SKELETON_MIN_STRING = 256  # longer JSON strings (base64 images) are values, never keys worth comparing
# past this many strings (a valid request of 32 frames has ~2000) the Python-level scan
# costs more than C's parse of the whole body (~2.5 us a string), which is used instead
SKELETON_MAX_STRINGS = 8192


def json_skeleton(body: bytes) -> bytes:
    """``body`` with every string longer than :data:`SKELETON_MIN_STRING` replaced by a short
    unique one: the same objects and keys, a fraction of the bytes.

    The duplicate-key pass parses this instead of the body, so it costs ~1 ms instead of
    ~40 ms for a 4 MB body of base64 images. Each replacement is unique (``"#0"``, ``"#1"``,
    ...), so no two different keys become equal. Returns ``body`` itself for a string left
    open (the real parser reports it) or a body of very many strings.
    """
    parts: list[bytes] = []
    pos = count = 0
    while True:
        start = body.find(b'"', pos)
        if start < 0:
            parts.append(body[pos:])
            return b"".join(parts)
        count += 1
        if count > SKELETON_MAX_STRINGS:
            return body
        end = start
        while True:  # the closing quote: one not escaped by an odd number of backslashes
            end = body.find(b'"', end + 1)
            if end < 0:
                return body
            k = end - 1
            while body[k] == 0x5C:  # stops at the opening quote at the latest
                k -= 1
            if (end - 1 - k) % 2 == 0:
                break
        if end - start > SKELETON_MIN_STRING:
            parts += [body[pos:start], b'"#%d"' % count]
        else:
            parts.append(body[pos : end + 1])
        pos = end + 1


def _duplicate(exc: DuplicateKey, encoding: str) -> BadRequest:
    message = f"body is not valid {encoding}: key {exc.key!r} appears twice in one object"
    return BadRequest(message, str(exc.key), code="duplicate_key")


def parse(model: type[BaseModel], body: bytes, binary: bool) -> Any:
    """Parse ``body`` into ``model``; 400 if it is not JSON/msgpack at all (or names a key twice),
    422 naming the field otherwise."""
    if binary:
        try:
            data = msgpack.unpackb(body, raw=False, strict_map_key=True, object_pairs_hook=_unique_pairs)
        except DuplicateKey as exc:
            raise _duplicate(exc, "msgpack") from None
        except Exception as exc:  # msgpack raises several unrelated types
            raise BadRequest(f"body is not valid msgpack: {type(exc).__name__}: {exc}", code="bad_msgpack") from None
        try:
            return model.model_validate(data)
        except ValidationError as exc:
            raise invalid(exc) from None
    try:
        # a first pass for duplicate keys only (pydantic's parser keeps the last), over the
        # body's skeleton: its bulk, the base64 images, holds no key
        json.loads(json_skeleton(body), object_pairs_hook=_unique_pairs)
    except DuplicateKey as exc:
        raise _duplicate(exc, "JSON") from None
    except (ValueError, RecursionError):
        pass  # not JSON at all: pydantic's parser below reports it with its position
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        first = exc.errors(include_url=False, include_input=False)[0]
        if first["type"] == "json_invalid":
            raise BadRequest(f"body is not valid JSON: {first['msg']}", code="bad_json") from None
        raise invalid(exc) from None


def invalid(exc: ValidationError) -> ServiceError:
    """A validation error as a client error; a frame list over the limit is 413, not 422."""
    first = exc.errors(include_url=False, include_input=False)[0]
    if first["type"] == "too_long" and tuple(first["loc"]) == ("frames",):
        limit = (first.get("ctx") or {}).get("max_length")
        return PayloadTooLarge(f"more than {limit} frames in one request", "frames", code="too_many_frames")
    return from_validation_error(exc)


def encode(reply: BaseModel, binary: bool) -> Response:
    """``reply`` as msgpack or JSON."""
    if binary:
        return Response(msgpack.packb(reply.model_dump(), use_bin_type=True), media_type="application/msgpack")
    return Response(reply.model_dump_json(), media_type="application/json")


def encode_message(payload: BaseModel | dict[str, Any], binary: bool) -> bytes | str:
    """One websocket message: msgpack bytes or JSON text."""
    if binary:
        body = payload.model_dump() if isinstance(payload, BaseModel) else payload
        return msgpack.packb(body, use_bin_type=True)
    return payload.model_dump_json() if isinstance(payload, BaseModel) else json.dumps(payload)
