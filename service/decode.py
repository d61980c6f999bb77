"""Image decoding for the service: JPEG via simplejpeg (libjpeg-turbo), PNG via Pillow.

The header is read first (for PNG by this module, before Pillow opens the file), so
an oversized or wrong-sized image is refused before any pixel is decoded. Only colour
images are taken: 8-bit RGB PNG and YCbCr/RGB JPEG; grayscale, alpha, palette,
16-bit and CMYK images are refused rather than silently converted (the model was
trained on RGB camera frames, and a silent conversion hides a client bug). Output is
always uint8 RGB (H, W, 3), C-contiguous.

The file must end where the image ends (a PNG at its ``IEND`` chunk, its chunk
structure and CRCs checked first, a JPEG at its ``EOI`` marker), and its size is
bounded by the pixels it holds (:func:`max_file_bytes`): a trailer is a client bug
or a smuggled payload, never part of the picture. Whatever a decoder raises on a
malformed file (Pillow raises ``SyntaxError``, ``IndexError``, ``struct.error`` among
others on broken chunks) is a 422 ``bad_image`` naming the camera, never a 500; only
``MemoryError`` (and what is no ``Exception``) propagates.
"""

from __future__ import annotations

import io
import zlib

import numpy as np
import simplejpeg
from PIL import Image

from service.errors import InvalidInput, PayloadTooLarge, ServiceError

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_COLORSPACES = ("YCbCr", "RGB")
PNG_COLOR_TYPES = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale + alpha", 6: "RGBA"}
PNG_CRITICAL = (b"IHDR", b"PLTE", b"IDAT", b"IEND")
JPEG_EOI = b"\xff\xd9"
# room for metadata (EXIF, ICC profiles, comments) on top of the pixel bound below
METADATA_ALLOWANCE_BYTES = 256 * 1024


def max_file_bytes(width: int, height: int) -> int:
    """The largest file accepted for a ``width`` x ``height`` RGB image.

    Twice the raw RGB size plus :data:`METADATA_ALLOWANCE_BYTES`: neither a JPEG (even at
    quality 100) nor a PNG (deflate's worst case adds ~0.03 %) needs more for its pixels.
    """
    return 2 * width * height * 3 + METADATA_ALLOWANCE_BYTES


def _check_extent(data: bytes, width: int, height: int, kind: str, field: str) -> None:
    """Refuse a file with bytes after its end marker, or one far larger than its pixels need."""
    limit = max_file_bytes(width, height)
    if len(data) > limit:
        raise InvalidInput(
            f"{kind} file of {len(data)} bytes for {width}x{height} pixels; at most {limit} bytes are accepted "
            "(trailing data after the image is refused)",
            field,
            code="bad_image",
        )
    if kind == "PNG":
        check_png_chunks(data, field)
    elif not data.endswith(JPEG_EOI):
        raise InvalidInput(
            "JPEG does not end with its EOI marker (FF D9): truncated, or trailing data after the image", field, code="bad_image"
        )


def check_png_chunks(data: bytes, field: str) -> None:
    """Walk a PNG's chunks (headers and CRCs only, no decoding): the structure the format requires.

    Every chunk within the file with a 4-letter type and its CRC right; no unknown critical
    chunk (an upper-case first letter: the format says a decoder must refuse one, Pillow
    skips it); the last chunk ``IEND``, with nothing after it.
    """
    pos, end = len(PNG_MAGIC), len(data)
    while True:
        if pos + 12 > end:
            raise InvalidInput(f"truncated PNG: a chunk at byte {pos} runs past the end (no IEND)", field, code="bad_image")
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        if length > end - pos - 12:
            raise InvalidInput(f"truncated PNG: chunk {kind!r} at byte {pos} claims {length} bytes", field, code="bad_image")
        if not kind.isalpha() or not kind.isascii():
            raise InvalidInput(f"PNG chunk at byte {pos} has the type {kind!r}, not four letters", field, code="bad_image")
        if kind[:1].isupper() and kind not in PNG_CRITICAL:
            raise InvalidInput(f"PNG has an unknown critical chunk {kind.decode()!r}", field, code="bad_image")
        crc = int.from_bytes(data[pos + 8 + length : pos + 12 + length], "big")
        if zlib.crc32(data[pos + 4 : pos + 8 + length]) != crc:
            raise InvalidInput(f"PNG chunk {kind.decode()!r} at byte {pos} fails its CRC", field, code="bad_image")
        pos += 12 + length
        if kind == b"IEND":
            break
    if pos != end:
        raise InvalidInput(f"PNG has {end - pos} bytes after its IEND chunk; trailing data is refused", field, code="bad_image")


def _undecodable(kind: str, exc: BaseException, field: str) -> InvalidInput:
    return InvalidInput(f"undecodable {kind}: {type(exc).__name__}: {exc}", field, code="bad_image")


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


def decode_image(data: bytes, expected_hw: tuple[int, int], max_pixels: int, field: str, out: np.ndarray | None = None) -> np.ndarray:
    """Decode JPEG or PNG bytes to uint8 RGB (H, W, 3) of exactly ``expected_hw``.

    With ``out`` (uint8, C-contiguous, ``expected_hw + (3,)``) the pixels are written
    there (a JPEG decoded straight into it) and ``out`` is returned; after an error its
    content is undefined.
    """
    kind = image_format(data)
    if kind == "jpeg":
        try:
            height, width, colorspace, _ = simplejpeg.decode_jpeg_header(data)
        except MemoryError:
            raise
        except Exception as exc:  # a malformed header: whatever the decoder raises, the client sent it
            raise _undecodable("JPEG", exc, field) from None
        _check_size(width, height, expected_hw, max_pixels, field)
        _check_extent(data, width, height, "JPEG", field)
        if colorspace not in JPEG_COLORSPACES:
            raise InvalidInput(
                f"JPEG colour space {colorspace}; the model takes colour (YCbCr or RGB) images", field, code="bad_image"
            )
        try:
            pixels = simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out)
        except MemoryError:
            raise
        except Exception as exc:
            raise _undecodable("JPEG", exc, field) from None
        if pixels.shape != (height, width, 3):
            raise InvalidInput("undecodable JPEG: the header and the image disagree", field, code="bad_image")
        return np.ascontiguousarray(pixels) if out is None else out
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
        _check_extent(data, width, height, "PNG", field)
        try:
            with Image.open(io.BytesIO(data), formats=["PNG"]) as img:
                if img.size != (width, height) or img.mode != "RGB":
                    raise InvalidInput("undecodable PNG: the header and the image disagree", field, code="bad_image")
                img.load()
                pixels = np.asarray(img, dtype=np.uint8)
        except (ServiceError, MemoryError):
            raise
        except Exception as exc:  # Pillow raises SyntaxError, IndexError, struct.error, zlib.error, ... on broken chunks
            raise _undecodable("PNG", exc, field) from None
        if pixels.shape != (height, width, 3):
            raise InvalidInput("undecodable PNG: the header and the image disagree", field, code="bad_image")
        return _into(pixels, out)
    raise InvalidInput("image is neither JPEG nor PNG (checked by its first bytes)", field, code="bad_image")


def _into(pixels: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    if out is None:
        return np.ascontiguousarray(pixels)
    out[...] = pixels
    return out


def raw_pixels(
    shape: list[int], data: bytes, expected_hw: tuple[int, int], max_pixels: int, field: str, out: np.ndarray | None = None
) -> np.ndarray:
    """Raw uint8 RGB bytes of ``shape`` (H, W, 3) to an array, size-checked like an image (copied into ``out`` if given;
    without it a read-only view of ``data``)."""
    height, width, channels = shape
    if channels != 3 or height <= 0 or width <= 0:
        raise InvalidInput(f"pixels.shape must be [height, width, 3], got {shape}", field + ".shape", code="bad_image")
    _check_size(width, height, expected_hw, max_pixels, field + ".shape")
    if len(data) != height * width * 3:
        raise InvalidInput(
            f"pixels.data has {len(data)} bytes; shape {shape} needs {height * width * 3}", field + ".data", code="bad_image"
        )
    return _into(np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3), out)
