"""Image decoding for the service: JPEG via simplejpeg (libjpeg-turbo), PNG via Pillow.

The header is read first, so an oversized or wrong-sized image is refused before
any pixel is decoded. Output is always uint8 RGB (H, W, 3), C-contiguous.
"""

from __future__ import annotations

import io

import numpy as np
import simplejpeg
from PIL import Image, UnidentifiedImageError

from service.errors import InvalidInput, PayloadTooLarge

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def image_format(data: bytes) -> str | None:
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if data.startswith(PNG_MAGIC):
        return "png"
    return None


def _check_size(width: int, height: int, expected_hw: tuple[int, int], max_pixels: int, field: str) -> None:
    if width * height > max_pixels:
        raise PayloadTooLarge(
            f"image is {width}x{height} = {width * height} pixels, more than the limit of {max_pixels}",
            field,
            code="too_many_pixels",
        )
    if (height, width) != tuple(expected_hw):
        raise InvalidInput(
            f"image is {width}x{height} (WxH); the model takes {expected_hw[1]}x{expected_hw[0]}: "
            "resize/crop on the client and describe it with post_rot/post_tran",
            field,
            code="wrong_image_size",
        )


def decode_image(data: bytes, expected_hw: tuple[int, int], max_pixels: int, field: str) -> np.ndarray:
    """Decode JPEG or PNG bytes to uint8 RGB (H, W, 3) of exactly ``expected_hw``."""
    kind = image_format(data)
    if kind == "jpeg":
        try:
            height, width, _, _ = simplejpeg.decode_jpeg_header(data)
        except ValueError as exc:
            raise InvalidInput(f"undecodable JPEG: {exc}", field, code="bad_image") from None
        _check_size(width, height, expected_hw, max_pixels, field)
        try:
            pixels = simplejpeg.decode_jpeg(data, colorspace="RGB")
        except ValueError as exc:
            raise InvalidInput(f"undecodable JPEG: {exc}", field, code="bad_image") from None
        return np.ascontiguousarray(pixels)
    if kind == "png":
        try:
            with Image.open(io.BytesIO(data), formats=["PNG"]) as img:
                width, height = img.size
                _check_size(width, height, expected_hw, max_pixels, field)
                img.load()
                if img.mode != "RGB":
                    img = img.convert("RGB")
                pixels = np.asarray(img, dtype=np.uint8)
        except (InvalidInput, PayloadTooLarge):
            raise
        except (OSError, ValueError, UnidentifiedImageError, Image.DecompressionBombError) as exc:
            raise InvalidInput(f"undecodable PNG: {exc}", field, code="bad_image") from None
        return np.ascontiguousarray(pixels)
    raise InvalidInput("image is neither JPEG nor PNG (checked by its first bytes)", field, code="bad_image")


def raw_pixels(shape: list[int], data: bytes, expected_hw: tuple[int, int], max_pixels: int, field: str) -> np.ndarray:
    """Raw uint8 RGB bytes of ``shape`` (H, W, 3) to an array, size-checked like an image."""
    height, width, channels = shape
    if channels != 3 or height <= 0 or width <= 0:
        raise InvalidInput(f"pixels.shape must be [height, width, 3], got {shape}", field + ".shape", code="bad_image")
    _check_size(width, height, expected_hw, max_pixels, field + ".shape")
    if len(data) != height * width * 3:
        raise InvalidInput(
            f"pixels.data has {len(data)} bytes; shape {shape} needs {height * width * 3}", field + ".data", code="bad_image"
        )
    return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
