"""Sync and async HTTP clients of the ResWorld service (httpx), one method per endpoint.

    with ResWorldClient("http://127.0.0.1:8000") as client:
        client.wait_ready()
        info = client.model()                 # ModelInfo
        result = client.plan(frame)           # FrameResult (frame: PlanFrame)
        with client.stream("car-1") as s:     # websocket, see clients.sdk.stream
            result = s.send(frame)

Results are the service's reply models (``service.schemas``). Error replies raise
:class:`clients.sdk.wire.APIError`; 503s are retried per :class:`RetryPolicy`
(honouring ``Retry-After``); transport failures raise httpx's own exceptions.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence
from typing import Any, Awaitable

import httpx

from service.schemas import (
    DeletedSession,
    FrameResult,
    HealthStatus,
    ModelInfo,
    PlanFrame,
    PlanRequest,
    PlanResponse,
    ReadyStatus,
    SessionInfo,
)

from .stream import AsyncSessionStream, SessionStream, websocket_url
from .wire import (
    MSGPACK_TYPE,
    ResWorldError,
    RetryPolicy,
    check_encoding,
    content_type,
    decode,
    encode,
    error_from_body,
    parse_retry_after,
)

DEFAULT_URL = "http://127.0.0.1:8000"
REQUEST_ID_HEADER = "X-Request-ID"
SESSION_HEADER = "X-Session-Id"  # the routing key of a consistent-hash router in front of replicas
# Sent once more when the connection closes before any response: a kept-alive connection that the server, or a
# router reloading gracefully, closed just as the request went out. A close seen cleanly is
# httpx.RemoteProtocolError; one that arrived while request bytes were still unread on the other side is a reset,
# httpx.ReadError or httpx.WriteError. Safe for these methods: GET reads, and a re-sent plan frame is answered as a
# replay of the first (or planned afresh when the first was never committed). Not DELETE (a repeat of one that ran
# would answer 404).
RESENT_ON_CLOSE = frozenset({"GET", "POST"})
CLOSED_BEFORE_REPLY = (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError)


class _Base:
    """What the sync and async clients share: headers, bodies, reply parsing."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        timeout_s: float | httpx.Timeout = 30.0,
        encoding: str = "json",
        retry: RetryPolicy | None = None,
        headers: dict[str, str] | None = None,
    ):
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.timeout = timeout_s if isinstance(timeout_s, httpx.Timeout) else httpx.Timeout(timeout_s)
        self.encoding = check_encoding(encoding)
        self.retry = retry or RetryPolicy()
        self.headers = {"User-Agent": "resworld-sdk", **(headers or {})}
        if api_key:
            self.headers["Authorization"] = f"Bearer {api_key}"

    @property
    def ws_url(self) -> str:
        return websocket_url(self.base_url)

    def _plan_body(self, frames: Sequence[PlanFrame] | PlanRequest, all_modes: bool) -> bytes:
        request = frames if isinstance(frames, PlanRequest) else PlanRequest(frames=list(frames), all_modes=all_modes)
        return encode(request, self.encoding)

    def _plan_headers(self, encoding: str, session_id: str | None = None) -> dict[str, str]:
        """Body type, and the session as ``X-Session-Id`` when the request holds one: a
        consistent-hash router (``resworld fleet``, docs/deploy.md) routes on it."""
        kind = content_type(encoding)
        headers = {"Content-Type": kind, "Accept": kind}
        if session_id is not None:
            headers[SESSION_HEADER] = session_id
        return headers

    @staticmethod
    def _one_session(frames: Sequence[PlanFrame] | PlanRequest) -> str | None:
        ids = {f.session_id for f in (frames.frames if isinstance(frames, PlanRequest) else frames)}
        return ids.pop() if len(ids) == 1 else None

    @staticmethod
    def _failure(response: httpx.Response) -> Exception:
        return error_from_body(
            response.content,
            response.headers.get("content-type"),
            response.status_code,
            response.headers.get(REQUEST_ID_HEADER),
            parse_retry_after(response.headers.get("retry-after")),
        )

    @staticmethod
    def _wait(policy: RetryPolicy, response: httpx.Response, attempt: int, waited_s: float) -> float | None:
        return policy.wait_s(attempt, response.status_code, parse_retry_after(response.headers.get("retry-after")), waited_s)

    @staticmethod
    def _plan_reply(response: httpx.Response) -> PlanResponse:
        binary = MSGPACK_TYPE in (response.headers.get("content-type") or "")
        return decode(response.content, PlanResponse, binary)


class ResWorldClient(_Base):
    """Blocking client. Args:

    base_url: ``http://host:port`` of the service.
    api_key: sent as ``Authorization: Bearer <key>`` (HTTP and websocket).
    timeout_s: per-request timeout (seconds, or an ``httpx.Timeout``).
    encoding: ``json`` (base64 images) or ``msgpack`` (binary images) for plan bodies.
    retry: 503 retry policy (default: 3 retries honouring Retry-After).
    transport: an httpx transport (tests); ``sleep``: the wait used between retries.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        timeout_s: float | httpx.Timeout = 30.0,
        encoding: str = "json",
        retry: RetryPolicy | None = None,
        headers: dict[str, str] | None = None,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ):
        super().__init__(base_url, api_key=api_key, timeout_s=timeout_s, encoding=encoding, retry=retry, headers=headers)
        self._http = httpx.Client(base_url=self.base_url, headers=self.headers, timeout=self.timeout, transport=transport)
        self._sleep = sleep

    def __enter__(self) -> "ResWorldClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, *, ok: tuple[int, ...] = (), **kwargs: Any) -> httpx.Response:
        """One request with the retry policy; an error status not in ``ok`` raises APIError."""
        waited = 0.0
        attempt = 0
        resent = False
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
            except CLOSED_BEFORE_REPLY:
                if resent or method not in RESENT_ON_CLOSE:
                    raise
                resent = True
                continue
            if response.status_code < 400 or response.status_code in ok:
                return response
            wait = self._wait(self.retry, response, attempt, waited)
            if wait is None:
                raise self._failure(response)
            self._sleep(wait)
            waited += wait
            attempt += 1

    # ------------------------------------------------------------------ planning

    def plan(self, frame: PlanFrame, all_modes: bool = False) -> FrameResult:
        """``POST /v1/plan`` with one frame."""
        return self.plan_batch([frame], all_modes).results[0]

    def plan_batch(self, frames: Sequence[PlanFrame] | PlanRequest, all_modes: bool = False) -> PlanResponse:
        """``POST /v1/plan`` with frames of one or many sessions; results in request order."""
        return self.plan_body(self._plan_body(frames, all_modes), session_id=self._one_session(frames))

    def plan_body(self, body: bytes, encoding: str | None = None, session_id: str | None = None) -> PlanResponse:
        """``POST /v1/plan`` with an already encoded :class:`PlanRequest` (load generators);
        ``session_id``: the one session it holds, if so (sent as ``X-Session-Id``)."""
        headers = self._plan_headers(encoding or self.encoding, session_id)
        return self._plan_reply(self.request("POST", "/v1/plan", content=body, headers=headers))

    def stream(self, session_id: str, encoding: str | None = None, open_timeout_s: float = 10.0) -> SessionStream:
        """Open ``WS /v1/sessions/{id}/stream`` (use as a context manager)."""
        return SessionStream.connect(
            self.ws_url, session_id, self.headers, encoding or self.encoding, self.timeout.read, open_timeout_s
        )

    # ------------------------------------------------------------------ sessions, model, health

    def get_session(self, session_id: str, digest: bool = False) -> SessionInfo:
        params = {"digest": "true"} if digest else None
        return SessionInfo.model_validate_json(self.request("GET", f"/v1/sessions/{session_id}", params=params).content)

    def delete_session(self, session_id: str) -> DeletedSession:
        return DeletedSession.model_validate_json(self.request("DELETE", f"/v1/sessions/{session_id}").content)

    def model(self) -> ModelInfo:
        return ModelInfo.model_validate_json(self.request("GET", "/v1/model").content)

    def healthz(self) -> HealthStatus:
        return HealthStatus.model_validate_json(self.request("GET", "/healthz").content)

    def readyz(self) -> ReadyStatus:
        """Readiness; a not-ready service (503) is a result here, not an error."""
        return ReadyStatus.model_validate_json(self.request("GET", "/readyz", ok=(503,)).content)

    def metrics(self) -> str:
        """``GET /metrics``: the Prometheus text exposition."""
        return self.request("GET", "/metrics").text

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.1) -> ReadyStatus:
        """Poll ``/readyz`` until ready; TimeoutError after ``timeout_s``, ResWorldError if loading failed."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                status = self.readyz()
                if status.ready:
                    return status
                _raise_if_failed(status)
            except httpx.TransportError:
                status = None
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{self.base_url} not ready after {timeout_s:g} s ({status.status if status else 'unreachable'})")
            self._sleep(poll_s)


class AsyncResWorldClient(_Base):
    """The same API as :class:`ResWorldClient`, awaitable (``httpx.AsyncClient``).

    ``limits`` bounds the connection pool (raise it for many concurrent sessions).
    """

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        timeout_s: float | httpx.Timeout = 30.0,
        encoding: str = "json",
        retry: RetryPolicy | None = None,
        headers: dict[str, str] | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        limits: httpx.Limits | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ):
        super().__init__(base_url, api_key=api_key, timeout_s=timeout_s, encoding=encoding, retry=retry, headers=headers)
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=self.headers, timeout=self.timeout, transport=transport, limits=limits or httpx.Limits()
        )
        self._sleep = sleep

    async def __aenter__(self) -> "AsyncResWorldClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def request(self, method: str, path: str, *, ok: tuple[int, ...] = (), **kwargs: Any) -> httpx.Response:
        waited = 0.0
        attempt = 0
        resent = False
        while True:
            try:
                response = await self._http.request(method, path, **kwargs)
            except CLOSED_BEFORE_REPLY:
                if resent or method not in RESENT_ON_CLOSE:
                    raise
                resent = True
                continue
            if response.status_code < 400 or response.status_code in ok:
                return response
            wait = self._wait(self.retry, response, attempt, waited)
            if wait is None:
                raise self._failure(response)
            await self._sleep(wait)
            waited += wait
            attempt += 1

    async def plan(self, frame: PlanFrame, all_modes: bool = False) -> FrameResult:
        return (await self.plan_batch([frame], all_modes)).results[0]

    async def plan_batch(self, frames: Sequence[PlanFrame] | PlanRequest, all_modes: bool = False) -> PlanResponse:
        return await self.plan_body(self._plan_body(frames, all_modes), session_id=self._one_session(frames))

    async def plan_body(self, body: bytes, encoding: str | None = None, session_id: str | None = None) -> PlanResponse:
        headers = self._plan_headers(encoding or self.encoding, session_id)
        return self._plan_reply(await self.request("POST", "/v1/plan", content=body, headers=headers))

    def stream(self, session_id: str, encoding: str | None = None, open_timeout_s: float = 10.0) -> AsyncSessionStream:
        """The session's websocket, opened by ``async with client.stream(id) as s`` (or ``await s.open()``)."""
        return AsyncSessionStream(self.ws_url, session_id, self.headers, encoding or self.encoding, self.timeout.read, open_timeout_s)

    async def get_session(self, session_id: str, digest: bool = False) -> SessionInfo:
        params = {"digest": "true"} if digest else None
        return SessionInfo.model_validate_json((await self.request("GET", f"/v1/sessions/{session_id}", params=params)).content)

    async def delete_session(self, session_id: str) -> DeletedSession:
        return DeletedSession.model_validate_json((await self.request("DELETE", f"/v1/sessions/{session_id}")).content)

    async def model(self) -> ModelInfo:
        return ModelInfo.model_validate_json((await self.request("GET", "/v1/model")).content)

    async def healthz(self) -> HealthStatus:
        return HealthStatus.model_validate_json((await self.request("GET", "/healthz")).content)

    async def readyz(self) -> ReadyStatus:
        return ReadyStatus.model_validate_json((await self.request("GET", "/readyz", ok=(503,))).content)

    async def metrics(self) -> str:
        return (await self.request("GET", "/metrics")).text

    async def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.1) -> ReadyStatus:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                status = await self.readyz()
                if status.ready:
                    return status
                _raise_if_failed(status)
            except httpx.TransportError:
                status = None
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{self.base_url} not ready after {timeout_s:g} s ({status.status if status else 'unreachable'})")
            await self._sleep(poll_s)


def _raise_if_failed(status: ReadyStatus) -> None:
    if status.status == "failed":
        raise ResWorldError(f"the service failed to load its model: {status.detail}")
