"""From a parsed request to engine inputs: the checks that need the manifest or geometry.

Runs for every frame of a request before any session is touched. Each failure is a
typed :class:`service.errors.ServiceError` naming the field, e.g.
``frames[0].cameras.CAM_FRONT.intrinsics``.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ValidationError

from resworld.geometry import can_bus_row, check_rigid, pose_from_record
from service.decode import decode_image, raw_pixels
from service.types import FrameInput
from service.errors import InvalidInput, field_path
from service.schemas import UNIT_QUATERNION_TOLERANCE, CameraInput, FrameBase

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
    if cam.image is not None:
        pixels = decode_image(cam.image, spec.image_hw, spec.max_pixels, join(field, "image"))
    else:
        assert cam.pixels is not None, "schema guarantees image or pixels"
        pixels = raw_pixels(cam.pixels.shape, cam.pixels.data, spec.image_hw, spec.max_pixels, join(field, "pixels"))
    # after the image: its size is what these ranges are relative to, and a wrong size is the first thing to fix
    check_input_intrinsics(k, post_rot, post_tran, spec.image_hw, join(field, "intrinsics"), ranges)
    return pixels, k, c2e, post_rot, post_tran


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


@dataclass(frozen=True, eq=False)
class Prepared:
    """One validated, decoded frame with its decode time and its content digest."""

    frame: FrameInput
    decode_ms: float
    digest: str  # frame_digest: recognises a re-sent frame


# FrameBase fields that are not part of a frame's content (how it is addressed or answered)
NOT_CONTENT = frozenset({"session_id", "all_modes"})


def frame_digest(frame: FrameBase) -> str:
    """A digest of everything a frame carries as sent (images as their bytes): equal for a re-send.

    Walks the model's fields, so a field added to the schema is covered without a change here.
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


def prepare_frame(
    frame: FrameBase,
    spec: InputSpec,
    field: str,
    map_cameras: Callable[[Callable[[str], tuple], Iterable[str]], Iterable[tuple]] = map,
) -> Prepared:
    """Validate and decode one frame; returns it, its decode time in ms and its digest.

    ``map_cameras`` maps the per-camera work over the model's camera names, in
    order (the service passes its decode pool's ``map`` to decode the cameras in
    parallel); an error is raised for the first camera in that order either way.
    """
    start = time.perf_counter()
    pose = check_frame(frame, spec, field)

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
    return Prepared(out, (time.perf_counter() - start) * 1e3, frame_digest(frame))
