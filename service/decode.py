"""Image decoding for the service: JPEG via simplejpeg (libjpeg-turbo), PNG via Pillow.

The header is read first (for PNG by this module, before Pillow opens the file), so
an oversized or wrong-sized image is refused before any pixel is decoded. Only colour
images are taken: 8-bit RGB PNG and YCbCr/RGB JPEG; grayscale, alpha, palette,
16-bit and CMYK images are refused rather than silently converted (the model was
trained on RGB camera frames, and a silent conversion hides a client bug). Output is
always uint8 RGB (H, W, 3), C-contiguous.
"""

from __future__ import annotations

import io

import numpy as np
import simplejpeg
from PIL import Image, UnidentifiedImageError

from service.errors import InvalidInput, PayloadTooLarge

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_COLORSPACES = ("YCbCr", "RGB")
PNG_COLOR_TYPES = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale + alpha", 6: "RGBA"}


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


def png_header(data: bytes, field: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk, read without Pillow."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise InvalidInput("undecodable PNG: no IHDR chunk after the signature", field, code="bad_image")
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return width, height, data[24], data[25]


def decode_image(data: bytes, expected_hw: tuple[int, int], max_pixels: int, field: str) -> np.ndarray:
    """Decode JPEG or PNG bytes to uint8 RGB (H, W, 3) of exactly ``expected_hw``."""
    kind = image_format(data)
    if kind == "jpeg":
        try:
            height, width, colorspace, _ = simplejpeg.decode_jpeg_header(data)
        except ValueError as exc:
            raise InvalidInput(f"undecodable JPEG: {exc}", field, code="bad_image") from None
        _check_size(width, height, expected_hw, max_pixels, field)
        if colorspace not in JPEG_COLORSPACES:
            raise InvalidInput(
                f"JPEG colour space {colorspace}; the model takes colour (YCbCr or RGB) images", field, code="bad_image"
            )
        try:
            pixels = simplejpeg.decode_jpeg(data, colorspace="RGB")
        except ValueError as exc:
            raise InvalidInput(f"undecodable JPEG: {exc}", field, code="bad_image") from None
        return np.ascontiguousarray(pixels)
    if kind == "png":
        width, height, depth, color = png_header(data, field)
        _check_size(width, height, expected_hw, max_pixels, field)
        if (depth, color) != (8, 2):
            raise InvalidInput(
                f"PNG is {depth}-bit {PNG_COLOR_TYPES.get(color, f'colour type {color}')}; "
                "the model takes 8-bit RGB: convert on the client",
                field,
                code="bad_image",
            )
        try:
            with Image.open(io.BytesIO(data), formats=["PNG"]) as img:
                if img.size != (width, height) or img.mode != "RGB":
                    raise InvalidInput("undecodable PNG: the header and the image disagree", field, code="bad_image")
                img.load()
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
