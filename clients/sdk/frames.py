"""Building request frames: image encoding and frame assembly, numpy + Pillow/simplejpeg.

Every frame a client sends is a :class:`service.schemas.PlanFrame` (HTTP) or
:class:`service.schemas.StreamFrame` (websocket); the helpers here only fill them
in from numpy arrays, image files or a synthetic-world frame. Conventions are those
of ``docs/conventions.md``: uint8 RGB images at the model's input size, intrinsics
of the original image, ``cam_to_ego`` OpenCV camera -> ego, ``ego_to_global`` 4x4.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from service.schemas import CameraInput, FrameBase, PlanFrame, RawPixels, StreamFrame

ImageFormat = Literal["jpeg", "png", "raw"]
IMAGE_FORMATS: tuple[str, ...] = ("jpeg", "png", "raw")
JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def encode_image(image: np.ndarray, image_format: str = "jpeg", quality: int = 90) -> bytes:
    """uint8 RGB (H, W, 3) to JPEG (simplejpeg, Pillow if absent) or PNG (Pillow) bytes."""
    pixels = _rgb(image)
    if image_format == "jpeg":
        try:
            import simplejpeg
        except ImportError:  # simplejpeg is optional on the client side
            simplejpeg = None
        if simplejpeg is not None:
            return simplejpeg.encode_jpeg(pixels, quality=int(quality), colorspace="RGB")
        return _pil_encode(pixels, "JPEG", quality=int(quality))
    if image_format == "png":
        return _pil_encode(pixels, "PNG", compress_level=1)
    raise ValueError(f"image_format must be 'jpeg' or 'png' to encode, got {image_format!r}")


def _pil_encode(pixels: np.ndarray, fmt: str, **options: Any) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format=fmt, **options)
    return buf.getvalue()


def _rgb(image: np.ndarray) -> np.ndarray:
    pixels = np.asarray(image)
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ValueError(f"images must be uint8 (H, W, 3) RGB, got {pixels.dtype} {pixels.shape}")
    return np.ascontiguousarray(pixels)


def read_image_file(path: str | Path) -> np.ndarray:
    """An image file (any format Pillow reads) as uint8 RGB (H, W, 3)."""
    from PIL import Image

    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"), dtype=np.uint8)


ImageLike = np.ndarray | bytes | str | Path


def camera_input(
    image: ImageLike,
    intrinsics: Any,
    cam_to_ego: Any,
    post_rot: Any | None = None,
    post_tran: Any | None = None,
    image_format: str = "jpeg",
    quality: int = 90,
) -> CameraInput:
    """One camera of a frame.

    ``image`` is a uint8 RGB array (encoded as ``image_format``: ``jpeg``, ``png`` or
    ``raw`` pixels), JPEG/PNG bytes (sent as they are), or a file path (a JPEG/PNG file
    is sent as it is; other formats are decoded and encoded as ``image_format``). The
    image must already have the model's input size; describe any resize/crop with
    ``post_rot``/``post_tran``.
    """
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
    if isinstance(image, (str, Path)):
        data = Path(image).read_bytes()
        image = data if data.startswith((JPEG_MAGIC, PNG_MAGIC)) else read_image_file(image)
    fields: dict[str, Any] = {
        "intrinsics": _matrix(intrinsics, (3, 3), "intrinsics"),
        "cam_to_ego": _matrix(cam_to_ego, (4, 4), "cam_to_ego"),
        "post_rot": None if post_rot is None else _matrix(post_rot, (3, 3), "post_rot"),
        "post_tran": None if post_tran is None else _matrix(post_tran, (3,), "post_tran"),
    }
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        if not data.startswith((JPEG_MAGIC, PNG_MAGIC)):
            raise ValueError("image bytes must be a JPEG or PNG file")
        return CameraInput(image=data, **fields)
    pixels = _rgb(image)
    if image_format == "raw":
        return CameraInput(pixels=RawPixels(shape=list(pixels.shape), data=pixels.tobytes()), **fields)
    return CameraInput(image=encode_image(pixels, image_format, quality), **fields)


def _matrix(value: Any, shape: tuple[int, ...], name: str) -> list:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr.tolist()


def make_frame(
    session_id: str | None,
    timestamp: float,
    command: str | int,
    ego_to_global: Any,
    cameras: Mapping[str, CameraInput],
    ego_status: Any | None = None,
    reset: bool = False,
) -> PlanFrame | StreamFrame:
    """A :class:`PlanFrame` (``session_id`` given) or a :class:`StreamFrame` (``None``)."""
    fields: dict[str, Any] = {
        "timestamp": float(timestamp),
        "command": command if isinstance(command, str) else int(command),
        "ego_to_global": _matrix(ego_to_global, (4, 4), "ego_to_global"),
        "cameras": dict(cameras),
        "ego_status": None if ego_status is None else _matrix(ego_status, (9,), "ego_status"),
        "reset": bool(reset),
    }
    if session_id is None:
        return StreamFrame(**fields)
    return PlanFrame(session_id=session_id, **fields)


def frame_from_arrays(
    session_id: str | None,
    timestamp: float,
    command: str | int,
    ego_to_global: Any,
    camera_names: Sequence[str],
    images: Sequence[ImageLike] | np.ndarray,
    intrinsics: Any,
    cam_to_ego: Any,
    post_rot: Any | None = None,
    post_tran: Any | None = None,
    ego_status: Any | None = None,
    reset: bool = False,
    image_format: str = "jpeg",
    quality: int = 90,
) -> PlanFrame | StreamFrame:
    """A frame from per-camera arrays in ``camera_names`` order: images (N, H, W, 3) (or a
    list of arrays, bytes or paths), intrinsics (N, 3, 3), cam_to_ego (N, 4, 4),
    post_rot (N, 3, 3), post_tran (N, 3)."""
    n = len(camera_names)
    if len(images) != n:
        raise ValueError(f"{len(images)} images for {n} cameras")
    cams = {
        name: camera_input(
            images[i],
            np.asarray(intrinsics)[i],
            np.asarray(cam_to_ego)[i],
            None if post_rot is None else np.asarray(post_rot)[i],
            None if post_tran is None else np.asarray(post_tran)[i],
            image_format,
            quality,
        )
        for i, name in enumerate(camera_names)
    }
    return make_frame(session_id, timestamp, command, ego_to_global, cams, ego_status, reset)


def frame_from_world(
    frame: Any,
    session_id: str | None = None,
    image_format: str = "jpeg",
    quality: int = 90,
    with_ego_status: bool = True,
    timestamp: float | None = None,
    reset: bool = False,
) -> PlanFrame | StreamFrame:
    """A synthetic-world frame (:class:`resworld_data.world.Frame`) as a request frame.

    The world renders at network size with identity ``post_rot``/zero ``post_tran``;
    the command is the one the world derived from its ground-truth future. Duck-typed,
    so importing this module does not import the world.
    """
    return frame_from_arrays(
        session_id,
        frame.timestamp if timestamp is None else timestamp,
        int(frame.command),
        frame.ego_to_global,
        list(frame.camera_names),
        frame.images,
        frame.intrinsics,
        frame.cam_to_ego,
        frame.post_rot,
        frame.post_tran,
        frame.ego_status if with_ego_status else None,
        reset,
        image_format,
        quality,
    )


def to_stream_frame(frame: FrameBase, all_modes: bool = False) -> StreamFrame:
    """Any frame as a websocket message (the session comes from the stream's path)."""
    if isinstance(frame, StreamFrame):
        return frame if frame.all_modes == all_modes else frame.model_copy(update={"all_modes": all_modes})
    return StreamFrame(**{k: getattr(frame, k) for k in FrameBase.model_fields}, all_modes=all_modes)


def to_plan_frame(frame: FrameBase, session_id: str) -> PlanFrame:
    """Any frame as a ``POST /v1/plan`` frame of ``session_id``."""
    if isinstance(frame, PlanFrame) and frame.session_id == session_id:
        return frame
    return PlanFrame(session_id=session_id, **{k: getattr(frame, k) for k in FrameBase.model_fields})
