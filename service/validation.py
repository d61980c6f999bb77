"""From a parsed request to engine inputs: the checks that need the manifest or geometry.

Runs for every frame of a request before any session is touched. Each failure is a
typed :class:`service.errors.ServiceError` naming the field, e.g.
``frames[0].cameras.CAM_FRONT.intrinsics``.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ValidationError

from resworld.geometry import can_bus_row, check_rigid, pose_from_record
from service.decode import decode_image, raw_pixels
from service.types import FrameInput
from service.errors import InvalidInput, field_path
from service.schemas import UNIT_QUATERNION_TOLERANCE, CameraInput, FrameBase, LoggedPose, RawPixels

# last named field of a pydantic error location -> error code
FIELD_CODES = {
    "command": "unknown_command",
    "session_id": "bad_session_id",
    "ego_to_global": "bad_pose",
    "can_bus_pose": "bad_pose",
    "cam_to_ego": "bad_pose",
    "intrinsics": "bad_intrinsics",
    "image": "bad_image",
    "pixels": "bad_image",
    "timestamp": "bad_timestamp",
    "ego_status": "bad_ego_status",
    "post_rot": "bad_augmentation",
    "post_tran": "bad_augmentation",
}


def from_validation_error(exc: ValidationError, prefix: str = "") -> InvalidInput:
    """The first pydantic error as an :class:`InvalidInput` with a dotted field path."""
    err = exc.errors(include_url=False, include_input=False)[0]
    # drop pydantic's union/validator tags ("literal[...]", "function-after[...]"): they are no field names
    loc = [p for p in err["loc"] if isinstance(p, int) or not any(c in p for c in "[(")]
    path = field_path(loc)
    if prefix:
        path = f"{prefix}.{path}" if path and not path.startswith("[") else f"{prefix}{path}"
    named = [p for p in loc if isinstance(p, str)]
    code = next((FIELD_CODES[p] for p in reversed(named) if p in FIELD_CODES), "invalid_field")
    message = err["msg"]
    if err["type"] == "extra_forbidden":
        code = "unknown_field"
        message = "unknown field"
    elif err["type"] == "missing":
        code = "missing_field"
    return InvalidInput(f"{path or 'body'}: {message}", path or None, code=code)


def join(prefix: str, name: str) -> str:
    """``frames[0]`` + ``cameras`` -> ``frames[0].cameras``; an empty prefix (websocket) adds nothing."""
    return f"{prefix}.{name}" if prefix else name


@dataclass(frozen=True)
class PhysicalRanges:
    """The physically plausible range of every number a frame carries (``docs/api.md``, "Ranges").

    Finite is not enough: a focal length of 1e300 is finite and turns every plan into
    NaN. Each bound is generous for any real rig and vehicle; a value outside gets 422
    naming the field.

    Args:
        max_abs_timestamp_s: |timestamp|, seconds (1e10 s is the year 2286 in Unix time).
        max_focal_px: fx and fy, pixels of the original image (> 0).
        max_abs_principal_px: |cx| and |cy|, pixels.
        min_focal_per_side, max_focal_per_side: the focal lengths on the model's input image
            (``post_rot``/``post_tran`` applied to ``intrinsics``) as a multiple of its longer
            side: 0.05 is a ~170 degree lens, 50 a ~1 degree telephoto.
        max_principal_margin: the principal point on the model's input image lies within
            this many image widths (heights) outside the image.
        min_abs_post_rot_det, max_abs_post_rot_det: |det(post_rot)|: a resize by 0.01 .. 100
            per image axis (a singular or near-singular augmentation is no resize).
        max_abs_camera_offset_m: |x|, |y|, |z| of a camera in the ego frame (cam_to_ego), metres.
        max_abs_position_m: |x|, |y|, |z| of the ego in the global frame (ego_to_global), metres.
        max_abs_post_rot: |entry| of the image-augmentation matrix (a resize scale is ~0.1 .. 10).
        max_abs_post_tran_px: |entry| of the image-augmentation translation, pixels.
        max_abs_acceleration_mps2: |a| per axis of ego_status[0:3], m/s^2 (10 g).
        max_abs_rotation_rate_rps: |omega| per axis of ego_status[3:6], rad/s.
        max_abs_speed_mps: |v| per axis of ego_status[6:9], m/s (360 km/h).
        max_quaternion_norm_error: | |q| - 1 | of ``can_bus_pose.rotation``.
        max_can_bus_offset_m, max_can_bus_angle_deg: how far ``can_bus_pose`` may be from
            ``ego_to_global``. nuScenes logs it at the LIDAR_TOP keyframe, at most ~50 ms
            from the key camera's pose (< 1 m and < 1 degree at highway speed); a larger
            gap is a pose of another frame or another car, and moves every plan.
    """

    max_abs_timestamp_s: float = 1e10
    max_focal_px: float = 1e5
    max_abs_principal_px: float = 1e5
    max_abs_camera_offset_m: float = 100.0
    max_abs_position_m: float = 1e7
    max_abs_post_rot: float = 1e3
    max_abs_post_tran_px: float = 1e5
    max_abs_acceleration_mps2: float = 100.0
    max_abs_rotation_rate_rps: float = 10.0
    max_abs_speed_mps: float = 100.0
    min_focal_per_side: float = 0.05
    max_focal_per_side: float = 50.0
    max_principal_margin: float = 1.0
    min_abs_post_rot_det: float = 1e-4
    max_abs_post_rot_det: float = 1e4
    max_quaternion_norm_error: float = UNIT_QUATERNION_TOLERANCE
    max_can_bus_offset_m: float = 5.0
    max_can_bus_angle_deg: float = 5.0


def check_range(values: np.ndarray, limit: float, what: str, field: str, code: str) -> None:
    """422 ``code`` on ``field`` unless every |value| <= ``limit``."""
    worst = float(np.max(np.abs(values))) if values.size else 0.0
    if not worst <= limit:
        raise InvalidInput(f"{what} must be within +-{limit:g}, got {worst:g}", field, code=code)


@dataclass(frozen=True)
class InputSpec:
    """What a frame must look like for this model."""

    cameras: tuple[str, ...]
    image_hw: tuple[int, int]
    max_pixels: int
    ranges: PhysicalRanges = PhysicalRanges()
    can_bus_rotation: str = "quaternion"  # CAN-bus [3:7] convention of the model (manifest config)


def check_intrinsics(k: np.ndarray, field: str, ranges: PhysicalRanges = PhysicalRanges()) -> None:
    """A pinhole [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with plausible focal lengths and principal point."""
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        raise InvalidInput("intrinsics must be a finite 3x3 matrix", field, code="bad_intrinsics")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InvalidInput(f"focal lengths must be positive, got fx={k[0, 0]:g}, fy={k[1, 1]:g}", field, code="bad_intrinsics")
    check_range(k[[0, 1], [0, 1]], ranges.max_focal_px, "focal lengths fx, fy (pixels)", field, "bad_intrinsics")
    check_range(k[[0, 1], [2, 2]], ranges.max_abs_principal_px, "principal point cx, cy (pixels)", field, "bad_intrinsics")
    zeros = [k[0, 1], k[1, 0], k[2, 0], k[2, 1]]
    if any(abs(z) > 1e-6 for z in zeros) or abs(k[2, 2] - 1.0) > 1e-6:
        raise InvalidInput("intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]", field, code="bad_intrinsics")


def check_input_intrinsics(
    k: np.ndarray, post_rot: np.ndarray, post_tran: np.ndarray, image_hw: tuple[int, int], field: str, ranges: PhysicalRanges
) -> None:
    """The camera as the model sees it: ``intrinsics`` after the augmentation, against the input image size.

    The raw intrinsics are in pixels of an original image whose size the service never
    sees, so their relative range is checked here, on the image the model gets.
    """
    aug = np.eye(3)
    aug[:2, :2], aug[:2, 2] = post_rot[:2, :2], post_tran[:2]
    seen = aug @ k
    height, width = image_hw
    side = max(height, width)
    focal = np.linalg.norm(seen[:2, :2], axis=0)  # per image axis, any in-plane rotation of the augmentation included
    low, high = ranges.min_focal_per_side * side, ranges.max_focal_per_side * side
    if not (np.all(focal >= low) and np.all(focal <= high)):
        raise InvalidInput(
            f"focal lengths on the {width}x{height} input image (post_rot applied) are {focal[0]:g}, {focal[1]:g} px; "
            f"they must be within {low:g} .. {high:g} px ({ranges.min_focal_per_side:g} .. "
            f"{ranges.max_focal_per_side:g} x the longer side)",
            field,
            code="bad_intrinsics",
        )
    margin = ranges.max_principal_margin
    cx, cy = seen[0, 2], seen[1, 2]
    if not (-margin * width <= cx <= (1 + margin) * width and -margin * height <= cy <= (1 + margin) * height):
        raise InvalidInput(
            f"principal point on the {width}x{height} input image (post_rot/post_tran applied) is ({cx:g}, {cy:g}); "
            f"it must lie within {margin:g} image sizes of the image",
            field,
            code="bad_intrinsics",
        )


def prepare_camera(cam: CameraInput, spec: InputSpec, field: str) -> tuple[np.ndarray, ...]:
    """One camera's checks in the contract's order (calibration, image, then the calibration on the image).

    The reference path: :func:`prepare_frame` runs it per camera when the vectorised
    checks (:func:`plausible_cameras`) do not pass, so the error a frame gets is the
    first one this order meets.
    """
    ranges = spec.ranges
    k = np.asarray(cam.intrinsics, dtype=np.float64)
    check_intrinsics(k, join(field, "intrinsics"), ranges)
    c2e = np.asarray(cam.cam_to_ego, dtype=np.float64)
    check_range(c2e[:3, 3], ranges.max_abs_camera_offset_m, "camera position (metres)", join(field, "cam_to_ego"), "bad_pose")
    problem = check_rigid(c2e)
    if problem:
        raise InvalidInput(f"cam_to_ego {problem}", join(field, "cam_to_ego"), code="bad_pose")
    post_rot = np.eye(3) if cam.post_rot is None else np.asarray(cam.post_rot, dtype=np.float64)
    check_range(post_rot, ranges.max_abs_post_rot, "post_rot entries", join(field, "post_rot"), "bad_augmentation")
    det = abs(float(np.linalg.det(post_rot)))
    if not ranges.min_abs_post_rot_det <= det <= ranges.max_abs_post_rot_det:
        raise InvalidInput(
            f"|det(post_rot)| is {det:g}; it must be within {ranges.min_abs_post_rot_det:g} .. "
            f"{ranges.max_abs_post_rot_det:g} (a resize by 0.01 .. 100 per axis)",
            join(field, "post_rot"),
            code="bad_augmentation",
        )
    post_tran = np.zeros(3) if cam.post_tran is None else np.asarray(cam.post_tran, dtype=np.float64)
    check_range(post_tran, ranges.max_abs_post_tran_px, "post_tran entries (pixels)", join(field, "post_tran"), "bad_augmentation")
    pixels = decode_camera(cam, spec, field)
    # after the image: its size is what these ranges are relative to, and a wrong size is the first thing to fix
    check_input_intrinsics(k, post_rot, post_tran, spec.image_hw, join(field, "intrinsics"), ranges)
    return pixels, k, c2e, post_rot, post_tran


def decode_camera(cam: CameraInput, spec: InputSpec, field: str, out: np.ndarray | None = None) -> np.ndarray:
    """The camera's image as uint8 RGB (H, W, 3): a JPEG/PNG decoded, or raw pixels size-checked (written into
    ``out`` when given)."""
    if cam.image is not None:
        return decode_image(cam.image, spec.image_hw, spec.max_pixels, join(field, "image"), out)
    assert cam.pixels is not None, "schema guarantees image or pixels"
    return raw_pixels(cam.pixels.shape, cam.pixels.data, spec.image_hw, spec.max_pixels, join(field, "pixels"), out)


# a computed quantity (a determinant, a product of matrices) passes the vectorised checks only
# this far inside its bound: batched and per-matrix numpy may round its last bit differently,
# and a value on the bound is left to the reference checks to decide
_INSIDE = 1e-9


def _all(mask: np.ndarray) -> bool:
    return bool(mask.all())  # the method: numpy's np.all wrapper adds microseconds a call on these small arrays


def _within(values: np.ndarray, low: float, high: float) -> bool:
    """Every value inside [low, high] by more than the rounding margin (NaN: False)."""
    pad = _INSIDE * max(abs(low), abs(high), 1.0)
    return _all((values >= low + pad) & (values <= high - pad))


_OFF_DIAGONAL = (np.array([0, 1, 2, 2]), np.array([1, 0, 0, 1]))


def plausible_cameras(calibration: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], spec: InputSpec) -> bool:
    """Every numeric check of :func:`prepare_camera` for all cameras at once, on stacked arrays.

    ``calibration`` is (intrinsics (N, 3, 3), cam_to_ego (N, 4, 4), post_rot (N, 3, 3),
    post_tran (N, 3)), float64. True only when each camera would pass its checks (entries
    compared exactly, computed quantities with :data:`_INSIDE` to spare); False sends the
    frame through the per-camera reference path, which names the first failure or,
    for a value on a bound, accepts it.
    """
    r = spec.ranges
    k, c2e, post_rot, post_tran = calibration
    if not (_all(np.isfinite(k)) and _all(np.isfinite(c2e))):
        return False
    fx, fy, cx, cy = k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]
    if not (_all(fx > 0) and _all(fy > 0)):
        return False
    if not (_all(np.abs(fx) <= r.max_focal_px) and _all(np.abs(fy) <= r.max_focal_px)):
        return False
    if not (_all(np.abs(cx) <= r.max_abs_principal_px) and _all(np.abs(cy) <= r.max_abs_principal_px)):
        return False
    if not (_all(np.abs(k[:, _OFF_DIAGONAL[0], _OFF_DIAGONAL[1]]) <= 1e-6) and _all(np.abs(k[:, 2, 2] - 1.0) <= 1e-6)):
        return False
    # cam_to_ego: position, then rigidity (resworld.geometry.check_rigid, tolerance 1e-3)
    if not _all(np.abs(c2e[:, :3, 3]) <= r.max_abs_camera_offset_m):
        return False
    tol = 1e-3 * (1.0 - 1e-6)
    if not _all(np.abs(c2e[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])) <= tol):
        return False
    rot = c2e[:, :3, :3]
    if not _all(np.abs(rot @ np.swapaxes(rot, 1, 2) - np.eye(3)) <= tol):
        return False
    if not _all(np.abs(np.linalg.det(rot) - 1.0) <= tol):
        return False
    # the image augmentation
    if not _all(np.abs(post_rot) <= r.max_abs_post_rot):
        return False
    if not _within(np.abs(np.linalg.det(post_rot)), r.min_abs_post_rot_det, r.max_abs_post_rot_det):
        return False
    if not _all(np.abs(post_tran) <= r.max_abs_post_tran_px):
        return False
    # the camera on the model's input image (check_input_intrinsics)
    aug = np.repeat(np.eye(3)[None], len(k), axis=0)
    aug[:, :2, :2], aug[:, :2, 2] = post_rot[:, :2, :2], post_tran[:, :2]
    seen = aug @ k
    height, width = spec.image_hw
    side = max(height, width)
    focal = np.linalg.norm(seen[:, :2, :2], axis=1)  # (N, 2): per image axis
    if not _within(focal, r.min_focal_per_side * side, r.max_focal_per_side * side):
        return False
    m = r.max_principal_margin
    return _within(seen[:, 0, 2], -m * width, (1 + m) * width) and _within(seen[:, 1, 2], -m * height, (1 + m) * height)


def check_frame(frame: FrameBase, spec: InputSpec, field: str) -> np.ndarray:
    """The frame-level checks (pose, camera names); returns the pose as float64 (4, 4)."""
    ranges = spec.ranges
    check_range(np.array([frame.timestamp]), ranges.max_abs_timestamp_s, "timestamp (seconds)", join(field, "timestamp"), "bad_timestamp")
    pose = np.asarray(frame.ego_to_global, dtype=np.float64)
    check_range(pose[:3, 3], ranges.max_abs_position_m, "ego position (metres)", join(field, "ego_to_global"), "bad_pose")
    if frame.ego_status is not None:
        status = np.asarray(frame.ego_status, dtype=np.float64)
        for part, limit, what in (
            (status[0:3], ranges.max_abs_acceleration_mps2, "acceleration ego_status[0:3] (m/s^2)"),
            (status[3:6], ranges.max_abs_rotation_rate_rps, "rotation rate ego_status[3:6] (rad/s)"),
            (status[6:9], ranges.max_abs_speed_mps, "velocity ego_status[6:9] (m/s)"),
        ):
            check_range(part, limit, what, join(field, "ego_status"), "bad_ego_status")
    problem = check_rigid(pose)
    if problem:
        raise InvalidInput(f"ego_to_global {problem}", join(field, "ego_to_global"), code="bad_pose")
    if frame.can_bus_pose is not None:
        check_can_bus_pose(frame.can_bus_pose.translation, frame.can_bus_pose.rotation, pose, join(field, "can_bus_pose"), ranges)
    missing = [c for c in spec.cameras if c not in frame.cameras]
    if missing:
        raise InvalidInput(
            f"camera {missing[0]} is missing; the model needs {list(spec.cameras)}",
            join(field, f"cameras.{missing[0]}"),
            code="missing_camera",
        )
    extra = [c for c in frame.cameras if c not in spec.cameras]
    if extra:
        raise InvalidInput(
            f"unknown camera {extra[0]!r}; the model's cameras are {list(spec.cameras)}",
            join(field, f"cameras.{extra[0]}"),
            code="unknown_camera",
        )
    return pose


def check_can_bus_pose(
    translation: list[float], rotation_wxyz: list[float], pose: np.ndarray, field: str, ranges: PhysicalRanges
) -> None:
    """The logged pose must be a position in range and agree with ``pose`` (ego_to_global).

    The CAN-bus vector is built from this pose while the history is aligned by
    ``ego_to_global``: two poses far apart would plan from a place the car is not.
    """
    t = np.asarray(translation, dtype=np.float64)
    check_range(t, ranges.max_abs_position_m, "ego position (metres)", join(field, "translation"), "bad_pose")
    offset = float(np.linalg.norm(t - pose[:3, 3]))
    if not offset <= ranges.max_can_bus_offset_m:
        raise InvalidInput(
            f"can_bus_pose.translation is {offset:.6g} m from ego_to_global's; at most {ranges.max_can_bus_offset_m:g} m",
            join(field, "translation"),
            code="bad_pose",
        )
    logged = pose_from_record(t, np.asarray(rotation_wxyz, dtype=np.float64))[:3, :3]
    cos = (float(np.trace(logged.T @ pose[:3, :3])) - 1.0) / 2.0
    angle = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    if not angle <= ranges.max_can_bus_angle_deg:
        raise InvalidInput(
            f"can_bus_pose.rotation is {angle:.4g} degrees from ego_to_global's; at most {ranges.max_can_bus_angle_deg:g} degrees",
            join(field, "rotation"),
            code="bad_pose",
        )


class Prepared:
    """One validated, decoded frame with its decode time and its content digest.

    The digest (:func:`frame_digest`: recognises a re-sent frame) is computed when it is
    first read, once: the planner reads it before the run only for a frame whose
    timestamp a committed one has, and otherwise while the engine runs the frame
    (``PrepareOptions.digest_while_running``), off the request's critical path.
    """

    __slots__ = ("frame", "decode_ms", "_source", "_digest_of", "_digest")

    def __init__(self, frame: FrameInput, decode_ms: float, source: FrameBase, digest_of: Callable[[FrameBase], str]):
        self.frame = frame
        self.decode_ms = decode_ms
        self._source, self._digest_of = source, digest_of
        self._digest: str | None = None

    @property
    def digest(self) -> str:
        if self._digest is None:
            self._digest = self._digest_of(self._source)
            self._source = None  # the request's frame (its image bytes) is not kept past its digest
        return self._digest


# FrameBase fields that are not part of a frame's content (how it is addressed or answered)
NOT_CONTENT = frozenset({"session_id", "all_modes"})


def frame_digest(frame: FrameBase) -> str:
    """A digest of everything a frame carries as sent (images as their bytes): equal for a re-send.

    Walks the model's fields, so a field added to the schema is covered without a change here.
    The reference for :func:`fast_frame_digest`, which gives the same value.
    """
    h = hashlib.blake2b(digest_size=20)

    def feed(value: object) -> None:
        if isinstance(value, BaseModel):
            for name in type(value).model_fields:
                if name not in NOT_CONTENT:
                    h.update(f"<{name}>".encode())
                    feed(getattr(value, name))
        elif isinstance(value, dict):
            for key in sorted(value):
                h.update(f"[{key}]".encode())
                feed(value[key])
        elif isinstance(value, (bytes, bytearray)):
            h.update(len(value).to_bytes(8, "little"))
            h.update(value)
        elif isinstance(value, list) and value and all(isinstance(v, (int, float, list)) and not isinstance(v, bool) for v in value):
            h.update(repr(np.shape(value)).encode())
            h.update(np.asarray(value, dtype=np.float64).tobytes())
        else:
            h.update(repr(value).encode())

    feed(frame)
    return h.hexdigest()


# the fields fast_frame_digest knows, in model order; a schema with others takes the generic walk
_FRAME_FIELDS = ("timestamp", "command", "ego_to_global", "cameras", "ego_status", "can_bus_pose", "reset")
_CAMERA_FIELDS = ("image", "pixels", "intrinsics", "cam_to_ego", "post_rot", "post_tran")
_PIXELS_FIELDS = ("shape", "dtype", "data")
_POSE_FIELDS = ("translation", "rotation")
_NONE = repr(None).encode()


def _content_fields(model: type[BaseModel]) -> tuple[str, ...]:
    return tuple(n for n in model.model_fields if n not in NOT_CONTENT)


@functools.cache  # per frame model, once: the schemas are fixed at import
def _fast_digest_applies(frame_model: type[FrameBase]) -> bool:
    return (
        _content_fields(frame_model) == _FRAME_FIELDS
        and _content_fields(CameraInput) == _CAMERA_FIELDS
        and _content_fields(RawPixels) == _PIXELS_FIELDS
        and _content_fields(LoggedPose) == _POSE_FIELDS
    )


def fast_frame_digest(frame: FrameBase) -> str:
    """:func:`frame_digest`'s value, fed from the known fields directly.

    The generic walk converts every numeric list twice (``np.shape`` and ``np.asarray``)
    and tests every element's type; the schema already fixed those shapes and types
    (strict floats, fixed lengths), so one conversion per list gives the same bytes. A
    frame model with fields other than the known ones takes the generic walk.
    """
    if not _fast_digest_applies(type(frame)):
        return frame_digest(frame)
    h = hashlib.blake2b(digest_size=20)
    update = h.update

    def numbers(value: list | None) -> None:
        # a fixed-shape list of floats (schema): what the walk's list branch feeds; None as its repr
        if value is None:
            update(_NONE)
            return
        a = np.asarray(value, dtype=np.float64)
        update(repr(a.shape).encode())
        update(a.tobytes())

    def blob(value: bytes | None) -> None:
        if value is None:
            update(_NONE)
            return
        update(len(value).to_bytes(8, "little"))
        update(value)

    update(b"<timestamp>" + repr(frame.timestamp).encode())
    update(b"<command>" + repr(frame.command).encode())
    update(b"<ego_to_global>")
    numbers(frame.ego_to_global)
    update(b"<cameras>")
    for key in sorted(frame.cameras):
        cam = frame.cameras[key]
        update(f"[{key}]".encode())
        update(b"<image>")
        blob(cam.image)
        update(b"<pixels>")
        if cam.pixels is None:
            update(_NONE)
        else:
            update(b"<shape>")
            numbers(cam.pixels.shape)
            update(b"<dtype>" + repr(cam.pixels.dtype).encode())
            update(b"<data>")
            blob(cam.pixels.data)
        for name in ("intrinsics", "cam_to_ego", "post_rot", "post_tran"):
            update(f"<{name}>".encode())
            numbers(getattr(cam, name))
    update(b"<ego_status>")
    numbers(frame.ego_status)
    update(b"<can_bus_pose>")
    if frame.can_bus_pose is None:
        update(_NONE)
    else:
        update(b"<translation>")
        numbers(frame.can_bus_pose.translation)
        update(b"<rotation>")
        numbers(frame.can_bus_pose.rotation)
    update(b"<reset>" + repr(frame.reset).encode())
    return h.hexdigest()


@dataclass(frozen=True)
class PrepareOptions:
    """Which implementation of each step :func:`prepare_frame` takes (the service's settings).

    Each fast path gives what its reference gives, the same errors included; the
    reference stays for ``resworld bench overhead`` to measure against and for the
    tests that compare the two.

    Args:
        vectorised_checks: check the numbers of all cameras at once (:func:`plausible_cameras`),
            the per-camera checks only for a frame that does not pass them.
        fast_digest: :func:`fast_frame_digest` instead of the generic walk.
        digest_while_running: leave the digest to its first read (:class:`Prepared`) instead of
            computing it here, before the frame can be planned.
    """

    vectorised_checks: bool = True
    fast_digest: bool = True
    digest_while_running: bool = True


def stacked_calibration(frame: FrameBase, spec: InputSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cameras' calibration stacked in the model's camera order, float64 (defaults filled in)."""
    cams = [frame.cameras[name] for name in spec.cameras]
    eye, zero = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [0.0, 0.0, 0.0]
    return (
        np.asarray([c.intrinsics for c in cams], dtype=np.float64),
        np.asarray([c.cam_to_ego for c in cams], dtype=np.float64),
        np.asarray([eye if c.post_rot is None else c.post_rot for c in cams], dtype=np.float64),
        np.asarray([zero if c.post_tran is None else c.post_tran for c in cams], dtype=np.float64),
    )


class CheckedCalibrations:
    """The calibrations that passed :func:`plausible_cameras` lately, by the bytes of their stacked arrays.

    A session's cameras rarely change from frame to frame, so a frame whose calibration
    is bit for bit one of these skips the checks: the same arrays passed them before.
    At most ``size`` are kept, the least recently seen forgotten first; shared by the
    event loop and the decode pool (a lock).
    """

    def __init__(self, size: int):
        self.size = size
        self._known: collections.OrderedDict[bytes, None] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._known)

    def plausible(self, calibration: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], spec: InputSpec) -> bool:
        """:func:`plausible_cameras`, answered from the calibrations seen when this one is among them."""
        key = b"".join(a.tobytes() for a in calibration)
        with self._lock:
            if key in self._known:
                self._known.move_to_end(key)
                return True
        if not plausible_cameras(calibration, spec):
            return False
        with self._lock:
            self._known[key] = None
            while len(self._known) > self.size:
                self._known.popitem(last=False)
        return True


def prepare_frame(
    frame: FrameBase,
    spec: InputSpec,
    field: str,
    map_cameras: Callable[[Callable[[str], tuple], Iterable[str]], Iterable[tuple]] = map,
    options: PrepareOptions = PrepareOptions(),
    checked: CheckedCalibrations | None = None,
) -> Prepared:
    """Validate and decode one frame; returns it, its decode time in ms and its digest.

    ``map_cameras`` maps the per-camera work over the model's camera names, in
    order (the service passes its decode pool's ``map`` to decode the cameras in
    parallel); an error is raised for the first camera in that order either way.
    ``options`` picks the fast or the reference implementation of each step; both
    give the same frame, digest and errors. ``checked`` (with the vectorised checks)
    skips them for a calibration that passed them lately.
    """
    start = time.perf_counter()
    pose = check_frame(frame, spec, field)
    calibration = stacked_calibration(frame, spec) if options.vectorised_checks else None
    plausible = plausible_cameras if checked is None else checked.plausible
    if calibration is not None and plausible(calibration, spec):
        # only the images are left to check: each decoded straight into its slot of the stack, the first bad one
        # in camera order named
        images = np.empty((len(spec.cameras), *spec.image_hw, 3), dtype=np.uint8)
        slots = {name: images[i] for i, name in enumerate(spec.cameras)}

        def image(name: str) -> np.ndarray:
            return decode_camera(frame.cameras[name], spec, join(field, f"cameras.{name}"), slots[name])

        for _ in map_cameras(image, spec.cameras):  # an error is raised in camera order
            pass
        intrinsics, cam_to_ego, post_rot, post_tran = calibration
    else:
        def camera(name: str) -> tuple:
            return prepare_camera(frame.cameras[name], spec, join(field, f"cameras.{name}"))

        per_cam = list(map_cameras(camera, spec.cameras))
        images, intrinsics, cam_to_ego, post_rot, post_tran = (np.stack(parts) for parts in zip(*per_cam))
    status = None if frame.ego_status is None else np.asarray(frame.ego_status, dtype=np.float64)
    can_pose, logged = pose, None
    if frame.can_bus_pose is not None:
        logged = np.asarray(frame.can_bus_pose.rotation, dtype=np.float64)
        can_pose = pose_from_record(frame.can_bus_pose.translation, logged)
    out = FrameInput(
        timestamp=float(frame.timestamp),
        command=frame.command_index,
        images=images,
        intrinsics=intrinsics,
        cam_to_ego=cam_to_ego,
        post_rot=post_rot,
        post_tran=post_tran,
        ego_to_global=pose,
        can_bus_row=can_bus_row(can_pose, status, spec.can_bus_rotation, logged),
    )
    prepared = Prepared(out, 0.0, frame, fast_frame_digest if options.fast_digest else frame_digest)
    if not options.digest_while_running:
        _ = prepared.digest  # computed now, inside the decode time
    prepared.decode_ms = (time.perf_counter() - start) * 1e3
    return prepared
