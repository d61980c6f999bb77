"""Request and reply models of the ResWorld service (``docs/api.md``).

The clients import these instead of redefining the payloads. One model serves
both wire encodings:

* JSON: ``bytes`` fields (``image``, ``pixels.data``) are base64 strings
  (standard or URL-safe alphabet, ``=`` padding required); parse with
  ``PlanRequest.model_validate_json``.
* msgpack (``Content-Type: application/msgpack``): the same map structure with
  ``bytes`` fields as msgpack bin; parse with ``PlanRequest.model_validate(msgpack.unpackb(body))``
  and build with ``msgpack.packb(request.model_dump())``.

Units and frames: timestamps in seconds; poses are 4x4 row-major ego-to-global
(ego: x forward, y left, z up, metres); ``cam_to_ego`` maps OpenCV camera axes
(x right, y down, z forward) into the ego frame; waypoints are cumulative
positions in the planning frame (x right, y forward, metres, ego origin) at
``step_s``, ``2 step_s``, ... (0.5 s .. 3.0 s for the shipped models).

Schema validation here checks structure, types and finiteness; the checks that
need the model's manifest (camera names, image size) or geometry (rigid poses,
intrinsics layout) live in ``service.validation``.
"""

from __future__ import annotations

import base64
import binascii
import re
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from resworld.commands import COMMANDS  # index order of the model's modes

# 1 .. 128 of [A-Za-z0-9_.:-], not all dots ("." and ".." are path segments, not ids)
SESSION_ID_PATTERN = r"^\.*[A-Za-z0-9_:-][A-Za-z0-9_.:-]*$"
SESSION_ID_MAX_LENGTH = 128
SESSION_ID_TEXT = "session id: 1 to 128 of `A-Za-z0-9_.:-`, not all dots"
_SESSION_ID = re.compile(SESSION_ID_PATTERN.removesuffix("$") + r"\Z")  # \Z: a trailing newline is no id


def session_id_problem(value: str) -> str | None:
    """What is wrong with ``value`` as a session id (``None``: nothing).

    The one session-id rule: the request bodies, the path parameters and the websocket
    routes all ask this, so a too-long id is told it is too long wherever it arrives.
    """
    if not value:
        return "session id is empty; it needs 1 to 128 characters"
    if len(value) > SESSION_ID_MAX_LENGTH:
        return f"session id is too long: {len(value)} characters, at most {SESSION_ID_MAX_LENGTH}"
    if _SESSION_ID.match(value) is None:
        return "session id may hold only `A-Za-z0-9_.:-` and must not be all dots"
    return None


def check_session_id(value: str) -> str:
    """``value`` if it is a valid session id; a pydantic error (code ``bad_session_id``) otherwise."""
    problem = session_id_problem(value)
    if problem is not None:
        raise PydanticCustomError("session_id", problem)
    return value


# the JSON schema keeps the pattern and the bounds for clients and generated tests
SESSION_ID_SCHEMA = {"pattern": SESSION_ID_PATTERN, "minLength": 1, "maxLength": SESSION_ID_MAX_LENGTH}
SessionId = Annotated[
    str,
    AfterValidator(check_session_id),
    Field(description=SESSION_ID_TEXT, json_schema_extra=SESSION_ID_SCHEMA),
]
ResetReason = Literal["session_start", "gap", "pose_jump", "client_reset", "evicted"]
CommandName = Literal["right", "left", "straight"]


@dataclass(frozen=True)
class RangeChecked:
    """Marks a numeric field whose range :mod:`service.validation` checks (``docs/api.md``, "Ranges").

    Used where a bound needs the manifest (image size), geometry (a rigid pose, the
    agreement of two poses) or a per-part limit (``ego_status``), so it cannot be a plain
    ``ge``/``le``. ``bounds`` names what holds it: ``service.validation.PhysicalRanges`` or
    ``InputSpec`` fields, or a check function there (``check_rigid``); the schema test
    fails for a numeric field with neither this nor ``ge``/``le``, and for a name that
    ``service.validation`` does not hold.
    """

    bounds: tuple[str, ...]


def ranged(*bounds: str) -> RangeChecked:
    """``RangeChecked`` of ``bounds``, short enough to sit in an ``Annotated``."""
    return RangeChecked(tuple(bounds))


UNIT_QUATERNION_TOLERANCE = 1e-3  # | |q| - 1 | accepted for a logged rotation quaternion

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vector3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Matrix3 = Annotated[list[Vector3], Field(min_length=3, max_length=3)]
Row4 = Annotated[list[Finite], Field(min_length=4, max_length=4)]
Matrix4 = Annotated[list[Row4], Field(min_length=4, max_length=4)]
EgoStatus = Annotated[list[Finite], Field(min_length=9, max_length=9)]
_BASE64 = re.compile(rb"[A-Za-z0-9+/_-]*={0,2}\Z")


def strict_base64(value: Any, info: ValidationInfo) -> Any:
    """A JSON ``bytes`` field: base64 with its padding, standard or URL-safe alphabet, nothing missing.

    Pydantic's own decoder accepts a string without its padding, so a string that lost
    its last character can still decode (to other bytes); this one refuses it. msgpack
    bodies carry bin, which passes through (a str there is refused by the strict type).
    """
    if info.mode != "json" or not isinstance(value, str):
        return value
    raw = value.encode("ascii", errors="replace")
    if len(raw) % 4 or _BASE64.match(raw) is None:
        raise PydanticCustomError(
            "base64",
            "must be base64 with its padding (a multiple of 4 characters of A-Z a-z 0-9 + / or - _, "
            "then = padding), got {length} characters",
            {"length": len(value)},
        )
    try:
        return base64.b64decode(raw.translate(bytes.maketrans(b"-_", b"+/")), validate=True)
    except binascii.Error as exc:
        raise PydanticCustomError("base64", "must be valid base64: {problem}", {"problem": str(exc)}) from None


Base64Bytes = Annotated[bytes, BeforeValidator(strict_base64)]
Waypoints = Annotated[list[list[float]], Field(description="(6, 2) cumulative waypoints, planning frame, metres")]


def command_index(command: str | int) -> int:
    """``"right" | "left" | "straight"`` or ``0 | 1 | 2`` to the model's mode index."""
    return COMMANDS.index(command) if isinstance(command, str) else int(command)


class _Wire(BaseModel):
    """Shared config: unknown fields are errors; no coercion between types (strict: a
    timestamp ``"3.0"`` or ``true`` is refused, an int is a valid float); bytes travel as
    base64 strings in JSON and as bin in msgpack (a str there is refused)."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        val_json_bytes="base64",
        ser_json_bytes="base64",
        protected_namespaces=(),
    )


# --------------------------------------------------------------------------- requests


class RawPixels(_Wire):
    """Decoded pixels instead of an encoded image: ``shape`` (H, W, 3), uint8 RGB, row-major."""

    shape: Annotated[
        list[int], Field(min_length=3, max_length=3, description="[height, width, 3]"), ranged("image_hw", "max_pixels")
    ]
    dtype: Literal["uint8"] = "uint8"
    data: Base64Bytes = Field(description="height * width * 3 bytes, RGB, row-major")


class CameraInput(_Wire):
    """One camera of one frame: the image and the calibration that goes with it.

    Exactly one of ``image`` (JPEG or PNG file bytes) and ``pixels`` (raw uint8 RGB).
    The image must already have the model's input size (manifest ``image_height`` x
    ``image_width``); ``post_rot``/``post_tran`` describe any resize/crop that got it
    there (original pixel (u, v), depth d -> post_rot @ (u, v, d) + post_tran).
    """

    image: Base64Bytes | None = Field(None, description="JPEG or PNG bytes (base64 in JSON)")
    pixels: RawPixels | None = Field(None, description="raw uint8 RGB pixels instead of an encoded image")
    intrinsics: Annotated[
        Matrix3, ranged("min_focal_per_side", "max_focal_per_side", "max_principal_margin", "max_focal_px", "max_abs_principal_px")
    ] = Field(description="3x3 [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels of the original image")
    cam_to_ego: Annotated[Matrix4, ranged("max_abs_camera_offset_m", "check_rigid")] = Field(
        description="4x4 rigid camera-to-ego transform (OpenCV camera axes)"
    )
    post_rot: Annotated[Matrix3, ranged("max_abs_post_rot", "min_abs_post_rot_det", "max_abs_post_rot_det")] | None = Field(
        None, description="3x3 image-augmentation rotation/scale; default identity"
    )
    post_tran: Annotated[Vector3, ranged("max_abs_post_tran_px")] | None = Field(
        None, description="3-vector image-augmentation translation; default zero"
    )

    @model_validator(mode="after")
    def _one_image(self) -> "CameraInput":
        if (self.image is None) == (self.pixels is None):
            raise ValueError("give exactly one of 'image' (JPEG/PNG bytes) and 'pixels' (raw uint8 RGB)")
        return self


class LoggedPose(_Wire):
    """An ego pose as a log records it: translation and rotation quaternion, the sign kept.

    For the CAN-bus vector of models trained on the released pipeline: its [3:7]
    entries repeat the logged quaternion's scalar part, sign included, which a 4x4
    matrix cannot carry; and it describes the LiDAR keyframe's pose, not the key camera's.
    """

    translation: Annotated[Vector3, ranged("max_abs_position_m", "max_can_bus_offset_m")] = Field(
        description="ego position in the global frame, metres; within max_can_bus_offset_m of ego_to_global's"
    )
    rotation: Annotated[Row4, ranged("max_quaternion_norm_error", "max_can_bus_angle_deg")] = Field(
        description="ego-to-global rotation quaternion (w, x, y, z) as logged, unit norm; within "
        "max_can_bus_angle_deg of ego_to_global's rotation"
    )

    @field_validator("rotation")
    @classmethod
    def _unit(cls, value: list[float]) -> list[float]:
        norm = sum(v * v for v in value) ** 0.5
        if not abs(norm - 1.0) <= UNIT_QUATERNION_TOLERANCE:
            raise ValueError(f"rotation must be a unit quaternion (w, x, y, z), got norm {norm:.6g}")
        return value


class FrameBase(_Wire):
    """The fields every frame carries, whatever the endpoint."""

    timestamp: Annotated[Finite, ranged("max_abs_timestamp_s")] = Field(
        description="capture time in seconds; strictly increasing within a session"
    )
    command: Literal["right", "left", "straight", 0, 1, 2] = Field(
        description='driving command: "right"|"left"|"straight" or 0|1|2'
    )
    ego_to_global: Annotated[Matrix4, ranged("max_abs_position_m", "check_rigid")] = Field(
        description="4x4 rigid ego pose (ego-to-global) at this frame"
    )
    cameras: dict[str, CameraInput] = Field(description="one entry per camera of the model's rig, by name")
    ego_status: Annotated[
        EgoStatus, ranged("max_abs_acceleration_mps2", "max_abs_rotation_rate_rps", "max_abs_speed_mps")
    ] | None = Field(
        None,
        description="optional 9 values in ego axes: acceleration xyz (m/s^2), rotation rate xyz (rad/s), velocity xyz (m/s)",
    )
    can_bus_pose: LoggedPose | None = Field(
        None,
        description="optional ego pose the CAN-bus vector is built from, as logged (nuScenes: the LIDAR_TOP "
        "keyframe's ego_pose record); default ego_to_global",
    )
    reset: bool = Field(False, description="drop the session's history before this frame (any timestamp is accepted)")

    @field_validator("command", mode="before")
    @classmethod
    def _no_bool(cls, value: Any) -> Any:
        # bool is an int subclass (True is not a command), and a Literal compares by value,
        # so 2.0 would pass as 2 although the contract says integer
        if isinstance(value, (bool, float)):
            raise ValueError(f'command must be "right", "left", "straight", 0, 1 or 2 (an integer), got {value!r}')
        return value

    @property
    def command_index(self) -> int:
        return command_index(self.command)


class PlanFrame(FrameBase):
    """One frame of a ``POST /v1/plan`` batch."""

    session_id: SessionId


class PlanRequest(_Wire):
    """``POST /v1/plan``: frames of one or many sessions (same-session frames run in timestamp order)."""

    frames: list[PlanFrame] = Field(min_length=1, description="frames to plan; replies come back in this order")
    all_modes: bool = Field(False, description="also return the trajectories of all three command modes")


def plan_request_model(max_frames: int) -> type[PlanRequest]:
    """``PlanRequest`` whose frame list is refused past ``max_frames`` while it is parsed,
    so that a body with 10 000 frames gets 413 before any frame's contents are read."""
    frames = Annotated[
        list[PlanFrame],
        Field(min_length=1, max_length=max_frames, description="frames to plan; replies come back in this order"),
    ]
    return create_model("PlanRequest", __base__=PlanRequest, __doc__=PlanRequest.__doc__, frames=(frames, ...))


class StreamFrame(FrameBase):
    """One websocket message on ``/v1/sessions/{id}/stream``; the session comes from the path."""

    session_id: SessionId | None = Field(None, description="optional; must equal the path's session id")
    all_modes: bool = Field(False, description="also return the trajectories of all three command modes")


# --------------------------------------------------------------------------- replies


class ModeWaypoints(_Wire):
    prior_waypoints: Waypoints
    final_waypoints: Waypoints


class HistorySlot(_Wire):
    """One of the T frames the model saw, order [t, t-1, ..., t-k]."""

    slot: int = Field(description="0 = the current frame, j = the frame wanted at t - j * history_spacing_s")
    target_timestamp: float = Field(description="the time this slot wanted (s)")
    timestamp: float = Field(description="the time of the frame used (s); the current frame's when it stood in")
    stand_in: bool = Field(description="no cached frame was within tolerance, so the current frame stood in")
    thinned: bool = Field(
        False,
        description="frames near the target were dropped by the per-session frame cap (max_frames_per_session), "
        "so the frame used may not be the nearest one the client sent",
    )


class HistoryInfo(_Wire):
    frames: list[HistorySlot]
    reset: bool = Field(description="the session's history was dropped before this frame")
    reset_reason: ResetReason | None = Field(
        None, description="why: session_start, gap, pose_jump, client_reset, evicted (the byte budget dropped the idle session)"
    )
    history_length: int = Field(description="frames cached in the session after this frame")
    source: Literal["memory", "store", "none"] | None = Field(
        None,
        description="where the session's history came from: this replica's memory, the shared store "
        "(the replica lacked the session or its copy was behind), or none (a new session)",
    )
    store: Literal["local", "written", "degraded"] | None = Field(
        None,
        description="the commit: local (in-process store), written (the shared store has it), degraded "
        "(the shared store was unreachable: this replica's memory only, written back when it returns)",
    )


class Timing(_Wire):
    """Where the time of one frame went, milliseconds. Stage times are those of the whole batch."""

    decode_ms: float = Field(description="validating and decoding this frame's images")
    queue_ms: float = Field(description="waiting for the engine (session lock excluded)")
    image_ms: float = Field(description="image stage of the batch")
    bev_ms: float = Field(description="bev stage of the batch")
    head_ms: float = Field(description="head of the batch")
    total_ms: float = Field(description="from request arrival to this frame's result")
    batch_size: int = Field(description="frames in the onnxruntime batch this frame ran in")


class ModelRef(_Wire):
    name: str
    version: str
    hash: str = Field(description="Manifest.model_hash: short hash over the three graphs")


class FrameResult(_Wire):
    """The plan for one frame."""

    session_id: str
    timestamp: float
    command: CommandName = Field(description="the commanded mode the waypoints below belong to")
    prior_waypoints: Waypoints = Field(description="commanded mode's prior trajectory (cumulative), planning frame, m")
    final_waypoints: Waypoints = Field(description="commanded mode's final (FGTR-refined) trajectory, planning frame, m")
    modes: dict[CommandName, ModeWaypoints] | None = Field(None, description="all three modes, with all_modes=true")
    history: HistoryInfo
    timing: Timing
    model: ModelRef
    replay: bool = Field(
        False, description="this frame re-sent a committed one (same timestamp and content): the first reply, nothing changed"
    )


class PlanResponse(_Wire):
    results: list[FrameResult] = Field(description="one result per request frame, in request order")


class SessionInfo(_Wire):
    session_id: str
    history_length: int = Field(description="cached frames")
    last_timestamp: float | None = Field(description="timestamp of the newest frame (s)")
    cached_bytes: int = Field(description="memory held by the cached stage outputs")
    frames_seen: int = Field(description="frames accepted since the session started")
    resets: int = Field(description="history resets since the session started (the first frame counts)")
    idle_s: float | None = Field(description="seconds since the session was last used (null: not held by this replica)")
    expires_in_s: float | None = Field(description="seconds until idle eviction (null: not held by this replica)")
    version: int = Field(0, description="commits of the session (the history store's version)")
    source: Literal["memory", "store"] = Field("memory", description="this replica's hot copy, or the shared store")
    digest: str | None = Field(None, description="sha256 over the session state, with ?digest=true")


class DeletedSession(_Wire):
    session_id: str
    deleted: bool
    freed_bytes: int


class SessionSummary(_Wire):
    session_id: str
    last_timestamp: float | None = Field(description="timestamp of the newest frame (s)")
    history_length: int = Field(description="cached frames")
    watchers: int = Field(description="open watch connections of this session on the replica that answers")
    held_here: bool = Field(True, description="the replica that answers holds the session (false: another replica, known from the store)")


class SessionList(_Wire):
    """The live sessions: with a shared history store every replica's (the store lists them), else this replica's."""

    sessions: list[SessionSummary]
    scope: Literal["replica", "fleet"] = Field(
        "replica", description="fleet: every replica's sessions (the shared store answered); replica: this replica's only "
        "(no shared store, or it is unreachable)"
    )
    truncated: bool = Field(False, description="more sessions exist than listed (the list stops at max_listed_sessions)")


class ModelInfo(_Wire):
    name: str
    version: str
    hash: str
    trained: bool = Field(description="false for a random-init export")
    weights_source: str
    state_dict_sha256: str | None = Field(
        description="sha256 over the weights (every tensor's key, dtype and bytes); null only for a manifest "
        "from before the field that was exported from a checkpoint file"
    )
    weights_file_sha256: str | None = Field(description="sha256 of the checkpoint file exported; null for a random init")
    temporal_mode: Literal["project", "warp"]
    num_frames: int = Field(description="T = k + 1 frames per plan")
    history_spacing_s: float
    history_tolerance_s: float = Field(description="the tolerance in use (manifest or settings override)")
    step_s: float
    waypoint_times_s: list[float]
    cameras: list[str] = Field(description="camera names in the model's order; every frame needs all of them")
    image_height: int
    image_width: int
    opset: int
    deform_op: str
    precision: dict[str, str] = Field(description="per graph: fp32, or int8 after `resworld quantize`")
    conventions: dict[str, str]
    parity: dict[str, Any]
    versions: dict[str, str]


class HealthStatus(_Wire):
    status: Literal["ok"] = "ok"


class ReadyStatus(_Wire):
    ready: bool
    status: Literal["loading", "warming_up", "ready", "failed"]
    detail: str | None = None


class ErrorDetail(_Wire):
    code: str = Field(description="stable machine-readable code (docs/api.md)")
    message: str
    field: str | None = Field(None, description="the offending field, e.g. frames[0].cameras.CAM_FRONT.image")


class ErrorResponse(_Wire):
    error: ErrorDetail
