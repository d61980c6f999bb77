"""Every knob of the inference service in one typed object.

Read from keyword arguments first, then from ``RESWORLD_*`` environment variables
(``RESWORLD_MODEL_DIR``, ``RESWORLD_MAX_BATCH_SIZE``, ...), then the defaults below.
``create_app(settings)`` takes one of these; nothing reads the environment later.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Configuration of one service process.

    Units are in the field names: ``_s`` seconds, ``_ms`` milliseconds, ``_m`` metres,
    ``_mps`` metres per second, ``_bytes`` bytes.
    """

    model_config = SettingsConfigDict(env_prefix="RESWORLD_", extra="forbid", protected_namespaces=())

    # --- model and runtime
    model_dir: Path = Field(description="exported model directory (manifest.json + three ONNX graphs)")
    host: str = Field("127.0.0.1", description="address `resworld serve` binds")
    port: int = Field(8000, ge=0, le=65535, description="port `resworld serve` binds")
    intra_op_threads: int = Field(0, ge=0, description="onnxruntime threads inside one op (0 = its default)")
    inter_op_threads: int = Field(1, ge=0, description="onnxruntime threads across ops")
    allow_spinning: bool = Field(False, description="let idle onnxruntime threads spin-wait (faster only on otherwise idle, dedicated cores)")
    graph_optimization: str = Field("all", description="onnxruntime graph optimisation: disable|basic|extended|all")
    verify_hashes: bool = Field(True, description="refuse graphs whose sha256 differs from the manifest")
    providers: list[str] = Field(
        ["CPUExecutionProvider"],
        description="onnxruntime execution providers in priority order, e.g. "
        '["CUDAExecutionProvider", "CPUExecutionProvider"] (GPU ones need the serve-gpu extra)',
    )
    provider_options: dict[str, dict[str, str]] = Field(
        default_factory=dict, description='per provider its options, e.g. {"CUDAExecutionProvider": {"device_id": "0"}}'
    )
    io_binding: bool = Field(
        False, description="run the graphs through onnxruntime IO binding (OrtValues on the first provider's device)"
    )
    enable_cpu_mem_arena: bool | None = Field(
        None,
        description="onnxruntime's CPU arena: faster small calls, but it keeps the largest call's peak (warm-up included). "
        "Unset: on for models smaller than the official input size (256 x 704), off from there up, where the arena held "
        "6.9 GiB after warm-up at batch 8 against 0.66 GiB without, for a frame time within 5 % (docs/deploy.md)",
    )
    arena_extend_strategy: str = Field(
        "next_power_of_two", description="CPU arena growth: next_power_of_two (onnxruntime's default) or same_as_requested"
    )
    warmup: bool = Field(True, description="run a dummy batch before /readyz turns ready")

    # --- request limits
    max_body_bytes: int = Field(64 * 1024 * 1024, gt=0, description="largest request body / websocket message")
    max_pixels: int = Field(16 * 1024 * 1024, gt=0, description="largest image (width x height) read from a header")
    max_frames_per_request: int = Field(32, gt=0, description="frames in one POST /v1/plan")
    decode_threads: int = Field(2, gt=0, description="threads that validate and decode request images")
    request_timeout_s: float = Field(
        30.0, gt=0, description="one deadline per request, from its arrival: body, decode, session lock and inference"
    )
    drain_timeout_s: float | None = Field(
        None, gt=0,
        description="after SIGTERM: how long requests in progress may finish before the process exits (websockets are "
        "closed with 1012 at once); unset: request_timeout_s + 5 s, so no request admitted before the signal is cut",
    )
    body_timeout_s: float = Field(
        10.0, gt=0, description="a request body not fully received this long after arrival gets 408 and its connection is closed"
    )
    max_inflight_requests: int = Field(
        64, gt=0, description="plan requests (HTTP and websocket messages) admitted at once; beyond: 503 before the body is read"
    )
    max_inflight_bytes: int = Field(
        256 * 1024 * 1024, gt=0, description="bytes of plan bodies admitted at once; beyond: 503 before the body is read"
    )

    min_body_rate_bytes_s: float = Field(
        16 * 1024,
        ge=0,
        description="a plan body must keep arriving at this average rate once body_rate_grace_s has passed, else 408 and "
        "closed (0: off); what keeps trickling bodies from holding in-flight slots",
    )
    body_rate_grace_s: float = Field(2.0, ge=0, description="time a body may take before min_body_rate_bytes_s applies")
    max_receiving_per_client: int = Field(
        16,
        ge=0,
        description="admitted plan requests of one client address whose bodies are still arriving; beyond: 503 `overloaded` "
        "for that address only (0: no share)",
    )

    # --- the request path's fast implementations (docs/architecture.md, "Request path"; `resworld bench overhead`)
    vectorised_checks: bool = Field(
        True,
        description="check the numbers of all cameras of a frame at once; a frame that fails goes through the per-camera "
        "checks, which name its first error (false: per-camera checks always, the reference path)",
    )
    fast_digest: bool = Field(
        True, description="compute a frame's replay digest from its known fields directly (the same value as the generic walk)"
    )
    digest_while_running: bool = Field(
        True,
        description="compute a frame's replay digest while the engine runs it (a frame whose timestamp a committed one "
        "has gets it first, to be recognised as a re-send); false: while decoding, before the run",
    )
    calibration_cache_size: int = Field(
        256,
        ge=0,
        description="calibrations (all cameras of a frame, bit for bit) remembered as having passed the vectorised "
        "checks, so the next frame with the same cameras skips them; about 2 KiB each (0: check every frame)",
    )
    inline_decode_max_pixels: int = Field(
        600_000,
        ge=0,
        description="a request whose frames hold at most this many pixels (frames x cameras x height x width) is validated "
        "and decoded on the event loop, with no thread hop; larger ones fan their cameras out to the decode pool (0: always "
        "the pool). The default takes tiny frames (147 456 pixels each) inline and every official one (1 081 344) to the pool",
    )
    inline_decode_threads: int = Field(
        2,
        ge=1,
        description="threads that decode the cameras of a request taken inline: the event loop and this many minus one "
        "decode-pool workers, each taking the next camera left, for frames with JPEG or PNG images while the request is "
        "the only one in flight and the engine is idle (raw pixels, other requests in flight or a busy engine: the event "
        "loop alone, as helpers then cost throughput; 1: the event loop alone always)",
    )
    inline_parse_max_bytes_msgpack: int = Field(
        4 * 1024 * 1024,
        ge=0,
        description="msgpack bodies up to this size are parsed on the event loop (binary images are a copy, not a decode); "
        "larger ones, and JSON bodies over 256 KiB, on a worker thread",
    )

    # --- connections (service/connections.py; docs/api.md, "Slow and hostile clients")
    http_parser: Literal["httptools", "h11"] = Field(
        "httptools",
        description="the HTTP/1.1 parser under the connection bounds: httptools (llhttp, in C) or h11 (pure Python, "
        "slower by 0.2 to 0.4 ms a request here); both give the same refusals",
    )
    header_timeout_s: float = Field(
        5.0, gt=0, description="a request head not complete this long after the connection opened (or its first byte) gets 408 and is closed"
    )
    max_header_bytes: int = Field(
        16 * 1024, ge=1024, description="request line plus headers, however the bytes arrive; beyond: 431 and closed"
    )
    keep_alive_timeout_s: float = Field(5.0, gt=0, description="idle time between requests after which a connection is closed")
    max_connections: int = Field(
        2048, gt=0, description="open connections (HTTP and websocket) at once; the one beyond gets 503 and is closed"
    )
    max_connections_per_client: int = Field(
        128,
        ge=0,
        description="open connections from one client address; the one beyond gets 503 and is closed (0: no cap; behind a "
        "proxy every connection comes from the proxy's address)",
    )

    # --- sessions
    session_ttl_s: float = Field(300.0, gt=0, description="idle time after which a session is evicted")
    max_sessions: int = Field(1024, gt=0, description="live sessions; a new one beyond this gets 503")
    max_frames_per_session: int = Field(
        48, ge=3, description="cached frames per session (24 Hz needs 29 within the 1.15 s horizon); beyond: thinned"
    )
    max_cached_bytes: int = Field(
        2 * 1024**3,
        gt=0,
        description="budget for the cached frames of all sessions; beyond: idle sessions are evicted, else 503",
    )
    replay_window: int = Field(8, ge=0, description="committed frames per session that an identical re-send is answered from")
    sweep_interval_s: float = Field(5.0, gt=0, description="how often expired sessions are swept")
    history_gap_s: float = Field(2.0, gt=0, description="a larger time step resets the session's history")
    pose_jump_m: float = Field(10.0, gt=0, description="displacement above which a pose jump may reset history")
    max_speed_mps: float = Field(70.0, gt=0, description="implied speed above which a displacement is a jump")
    history_tolerance_s: float | None = Field(
        None, gt=0, description="override the manifest's history_tolerance_s (how far a history frame may sit from its target time)"
    )

    # --- the history store (docs/deploy.md)
    store_url: str | None = Field(
        None,
        description="where session history lives: unset for this process's memory, or a store shared by replicas: "
        "redis://host:port/db (also rediss://, unix://, valkey://) for one Redis or Valkey server, "
        "redis+cluster://host:port[,host:port...] (also rediss+cluster://) for a Redis or Valkey Cluster",
    )
    max_listed_sessions: int = Field(1000, gt=0, description="sessions GET /v1/sessions lists at most (then truncated: true)")
    store_timeout_s: float = Field(0.5, gt=0, description="per store command; a slower store counts as down")
    store_retry_max_s: float = Field(10.0, gt=0, description="longest backoff between tries while the store is down")
    replica_id: str | None = Field(
        None, description="this replica's name in the X-Replica-Id reply header (default hostname:port)"
    )

    # --- dynamic batching
    max_batch_size: int = Field(8, gt=0, description="frames in one onnxruntime batch")
    max_queue_delay_ms: float = Field(
        0.0, ge=0, description="how long the first frame of a batch waits for company (0: batch only what is already queued)"
    )
    max_queue_size: int = Field(64, gt=0, description="frames waiting for the engine; beyond this: 503")
    retry_after_s: int = Field(1, ge=0, description="Retry-After header on 503")

    # --- watching (WS /v1/sessions/{id}/watch, the viewer page)
    max_watchers: int = Field(16, ge=0, description="watch connections at once, all sessions; beyond: refused (close code 1013)")
    watch_queue_frames: int = Field(
        4, gt=0, description="frames a watcher may fall behind; beyond, its oldest are dropped (the session never waits)"
    )

    # --- access
    api_key: SecretStr | None = Field(None, description="when set, /v1/* and /plan need `Authorization: Bearer <key>`")
    log_level: str = Field("info", description="log level of the service logger and uvicorn")

    @property
    def replica_name(self) -> str:
        """``replica_id``, or hostname:port."""
        return self.replica_id or f"{socket.gethostname()}:{self.port}"

    @model_validator(mode="after")
    def _check(self) -> "Settings":
        if self.graph_optimization not in ("disable", "basic", "extended", "all"):
            raise ValueError("graph_optimization must be one of disable, basic, extended, all")
        if self.arena_extend_strategy not in ("next_power_of_two", "same_as_requested"):
            raise ValueError("arena_extend_strategy must be one of next_power_of_two, same_as_requested")
        if not self.providers:
            raise ValueError("providers: at least one execution provider is needed")
        stray = [p for p in self.provider_options if p not in self.providers]
        if stray:
            raise ValueError(f"provider_options: {stray} are not in providers {self.providers}")
        if self.drain_timeout_s is not None and self.drain_timeout_s < self.request_timeout_s:
            raise ValueError("drain_timeout_s must be >= request_timeout_s (else a shutdown cuts requests it admitted)")
        if self.max_queue_size < self.max_batch_size:
            # a queue shorter than a batch could never fill one: refused rather than silently wasteful
            raise ValueError("max_queue_size must be >= max_batch_size")
        from service.store import check_store_url  # the store's own parser: one definition of a valid URL

        check_store_url(self.store_url)
        if self.max_inflight_bytes < self.max_body_bytes:
            raise ValueError("max_inflight_bytes must be >= max_body_bytes (else a largest body could never be admitted)")
        if self.max_connections_per_client > self.max_connections:
            raise ValueError("max_connections_per_client must be <= max_connections")
        return self

    @property
    def drain_s(self) -> float:
        """The graceful-shutdown budget: ``drain_timeout_s``, or the request deadline plus 5 s."""
        return self.request_timeout_s + 5.0 if self.drain_timeout_s is None else self.drain_timeout_s
