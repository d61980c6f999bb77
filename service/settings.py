"""Every knob of the inference service in one typed object.

Read from keyword arguments first, then from ``RESWORLD_*`` environment variables
(``RESWORLD_MODEL_DIR``, ``RESWORLD_MAX_BATCH_SIZE``, ...), then the defaults below.
``create_app(settings)`` takes one of these; nothing reads the environment later.
"""

from __future__ import annotations

from pathlib import Path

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
    warmup: bool = Field(True, description="run a dummy batch before /readyz turns ready")

    # --- request limits
    max_body_bytes: int = Field(64 * 1024 * 1024, gt=0, description="largest request body / websocket message")
    max_pixels: int = Field(16 * 1024 * 1024, gt=0, description="largest image (width x height) read from a header")
    max_frames_per_request: int = Field(32, gt=0, description="frames in one POST /v1/plan")
    decode_threads: int = Field(2, gt=0, description="threads that validate and decode request images")
    request_timeout_s: float = Field(30.0, gt=0, description="longest wait for a session lock or a batch result")

    # --- sessions
    session_ttl_s: float = Field(300.0, gt=0, description="idle time after which a session is evicted")
    max_sessions: int = Field(1024, gt=0, description="live sessions; a new one beyond this gets 503")
    sweep_interval_s: float = Field(5.0, gt=0, description="how often expired sessions are swept")
    history_gap_s: float = Field(2.0, gt=0, description="a larger time step resets the session's history")
    pose_jump_m: float = Field(10.0, gt=0, description="displacement above which a pose jump may reset history")
    max_speed_mps: float = Field(70.0, gt=0, description="implied speed above which a displacement is a jump")
    history_tolerance_s: float | None = Field(
        None, gt=0, description="override the manifest's history_tolerance_s (how far a history frame may sit from its target time)"
    )

    # --- dynamic batching
    max_batch_size: int = Field(8, gt=0, description="frames in one onnxruntime batch")
    max_queue_delay_ms: float = Field(
        0.0, ge=0, description="how long the first frame of a batch waits for company (0: batch only what is already queued)"
    )
    max_queue_size: int = Field(64, gt=0, description="frames waiting for the engine; beyond this: 503")
    retry_after_s: int = Field(1, ge=0, description="Retry-After header on 503")

    # --- access
    api_key: SecretStr | None = Field(None, description="when set, /v1/* and /plan need `Authorization: Bearer <key>`")
    log_level: str = Field("info", description="log level of the service logger and uvicorn")

    @model_validator(mode="after")
    def _check(self) -> "Settings":
        if self.graph_optimization not in ("disable", "basic", "extended", "all"):
            raise ValueError("graph_optimization must be one of disable, basic, extended, all")
        if self.max_queue_size < self.max_batch_size:
            raise ValueError("max_queue_size must be >= max_batch_size")
        return self
