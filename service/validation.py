"""From a parsed request to engine inputs: the checks that need the manifest or geometry.

Runs for every frame of a request before any session is touched. Each failure is a
typed :class:`service.errors.ServiceError` naming the field, e.g.
``frames[0].cameras.CAM_FRONT.intrinsics``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError

from resworld.geometry import can_bus_row, check_rigid
from service.decode import decode_image, raw_pixels
from service.engine import FrameInput
from service.errors import InvalidInput, field_path
from service.schemas import CameraInput, FrameBase

# last named field of a pydantic error location -> error code
FIELD_CODES = {
    "command": "unknown_command",
    "session_id": "bad_session_id",
    "ego_to_global": "bad_pose",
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
class InputSpec:
    """What a frame must look like for this model."""

    cameras: tuple[str, ...]
    image_hw: tuple[int, int]
    max_pixels: int


def check_intrinsics(k: np.ndarray, field: str) -> None:
    """A pinhole [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with positive focal lengths."""
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        raise InvalidInput("intrinsics must be a finite 3x3 matrix", field, code="bad_intrinsics")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InvalidInput(f"focal lengths must be positive, got fx={k[0, 0]:g}, fy={k[1, 1]:g}", field, code="bad_intrinsics")
    zeros = [k[0, 1], k[1, 0], k[2, 0], k[2, 1]]
    if any(abs(z) > 1e-6 for z in zeros) or abs(k[2, 2] - 1.0) > 1e-6:
        raise InvalidInput("intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]", field, code="bad_intrinsics")


def prepare_camera(cam: CameraInput, spec: InputSpec, field: str) -> tuple[np.ndarray, ...]:
    k = np.asarray(cam.intrinsics, dtype=np.float64)
    check_intrinsics(k, join(field, "intrinsics"))
    c2e = np.asarray(cam.cam_to_ego, dtype=np.float64)
    problem = check_rigid(c2e)
    if problem:
        raise InvalidInput(f"cam_to_ego {problem}", join(field, "cam_to_ego"), code="bad_pose")
    post_rot = np.eye(3) if cam.post_rot is None else np.asarray(cam.post_rot, dtype=np.float64)
    if abs(np.linalg.det(post_rot)) < 1e-9:
        raise InvalidInput("post_rot must be invertible", join(field, "post_rot"), code="bad_augmentation")
    post_tran = np.zeros(3) if cam.post_tran is None else np.asarray(cam.post_tran, dtype=np.float64)
    if cam.image is not None:
        pixels = decode_image(cam.image, spec.image_hw, spec.max_pixels, join(field, "image"))
    else:
        assert cam.pixels is not None, "schema guarantees image or pixels"
        pixels = raw_pixels(cam.pixels.shape, cam.pixels.data, spec.image_hw, spec.max_pixels, join(field, "pixels"))
    return pixels, k, c2e, post_rot, post_tran


def check_frame(frame: FrameBase, spec: InputSpec, field: str) -> np.ndarray:
    """The frame-level checks (pose, camera names); returns the pose as float64 (4, 4)."""
    pose = np.asarray(frame.ego_to_global, dtype=np.float64)
    problem = check_rigid(pose)
    if problem:
        raise InvalidInput(f"ego_to_global {problem}", join(field, "ego_to_global"), code="bad_pose")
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


def prepare_frame(
    frame: FrameBase,
    spec: InputSpec,
    field: str,
    map_cameras: Callable[[Callable[[str], tuple], Iterable[str]], Iterable[tuple]] = map,
) -> tuple[FrameInput, float]:
    """Validate and decode one frame; returns it and its decode time in ms.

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
    out = FrameInput(
        timestamp=float(frame.timestamp),
        command=frame.command_index,
        images=images,
        intrinsics=intrinsics,
        cam_to_ego=cam_to_ego,
        post_rot=post_rot,
        post_tran=post_tran,
        ego_to_global=pose,
        can_bus_row=can_bus_row(pose, status),
    )
    return out, (time.perf_counter() - start) * 1e3
