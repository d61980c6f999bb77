"""Image decoding: exact PNG, JPEG via simplejpeg, size checks before decoding."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
import simplejpeg
from PIL import Image

from service.decode import decode_image, max_file_bytes, raw_pixels
from service.errors import InvalidInput, PayloadTooLarge

HW = (24, 40)
FIELD = "frames[0].cameras.CAM_FRONT.image"


def png(image: np.ndarray, mode: str | None = None) -> bytes:
    buf = io.BytesIO()
    img = Image.fromarray(image)
    if mode:
        img = img.convert(mode)
    img.save(buf, format="PNG")
    return buf.getvalue()


@pytest.fixture
def image():
    return np.random.default_rng(0).integers(0, 256, (*HW, 3), dtype=np.uint8)


def test_png_is_lossless(image):
    out = decode_image(png(image), HW, 10**6, FIELD)
    assert out.dtype == np.uint8 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, image)


@pytest.mark.parametrize("mode,name", [("L", "grayscale"), ("RGBA", "RGBA"), ("P", "palette"), ("LA", "grayscale + alpha")])
def test_png_that_is_not_rgb_is_refused_not_converted(image, mode, name):
    with pytest.raises(InvalidInput) as info:
        decode_image(png(image, mode), HW, 10**6, FIELD)
    assert (info.value.code, info.value.field) == ("bad_image", FIELD)
    assert name in info.value.message and "8-bit RGB" in info.value.message


def test_grayscale_jpeg_is_refused(image):
    gray = simplejpeg.encode_jpeg(np.ascontiguousarray(image[..., :1]), colorspace="GRAY")
    with pytest.raises(InvalidInput) as info:
        decode_image(gray, HW, 10**6, FIELD)
    assert info.value.code == "bad_image" and "Gray" in info.value.message


def test_png_header_claiming_huge_size_is_413_before_pillow(image):
    data = bytearray(png(image))
    data[16:20] = (100_000).to_bytes(4, "big")  # IHDR width: 100000 x 24 pixels claimed
    with pytest.raises(PayloadTooLarge) as info:
        decode_image(bytes(data), HW, 10**6, FIELD)
    assert (info.value.code, info.value.status, info.value.field) == ("too_many_pixels", 413, FIELD)
    data[16:20] = (60_000).to_bytes(4, "big")
    data[20:24] = (60_000).to_bytes(4, "big")  # 3.6e9 pixels: past Pillow's own decompression-bomb check
    with pytest.raises(PayloadTooLarge):
        decode_image(bytes(data), HW, 10**8, FIELD)


def test_jpeg(image):
    data = simplejpeg.encode_jpeg(image, quality=95, colorspace="RGB")
    out = decode_image(data, HW, 10**6, FIELD)
    assert out.shape == (*HW, 3)
    assert np.abs(out.astype(int) - image.astype(int)).mean() < 40  # lossy, but the same picture


def test_wrong_size(image):
    with pytest.raises(InvalidInput) as info:
        decode_image(png(image[:-1]), HW, 10**6, FIELD)
    assert (info.value.code, info.value.field, info.value.status) == ("wrong_image_size", FIELD, 422)
    with pytest.raises(InvalidInput):
        decode_image(simplejpeg.encode_jpeg(np.ascontiguousarray(image[:, :-8])), HW, 10**6, FIELD)


def test_too_many_pixels_is_refused_from_the_header(image):
    with pytest.raises(PayloadTooLarge) as info:
        decode_image(png(image), HW, HW[0] * HW[1] - 1, FIELD)
    assert (info.value.code, info.value.status) == ("too_many_pixels", 413)


@pytest.mark.parametrize(
    "data",
    [b"", b"GIF89a....", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40, b"\xff\xd8\xff" + b"\x00" * 40],
)
def test_undecodable(data):
    with pytest.raises(InvalidInput) as info:
        decode_image(data, HW, 10**6, FIELD)
    assert (info.value.code, info.value.field) == ("bad_image", FIELD)


def test_truncated_files(image):
    for data in (png(image)[:-40], simplejpeg.encode_jpeg(image)[:60]):
        with pytest.raises(InvalidInput) as info:
            decode_image(data, HW, 10**6, FIELD)
        assert info.value.code == "bad_image"


def test_raw_pixels(image):
    np.testing.assert_array_equal(raw_pixels([*HW, 3], image.tobytes(), HW, 10**6, "p"), image)
    with pytest.raises(InvalidInput) as info:
        raw_pixels([*HW, 3], image.tobytes()[:-1], HW, 10**6, "p")
    assert info.value.field == "p.data"
    with pytest.raises(InvalidInput) as info:
        raw_pixels([HW[0], HW[1], 4], image.tobytes(), HW, 10**6, "p")
    assert info.value.field == "p.shape"


def test_a_png_must_end_at_its_iend_chunk(image):
    data = png(image)
    for trailer in (b"\x00", b"garbage", data):
        with pytest.raises(InvalidInput) as info:
            decode_image(data + trailer, HW, 10**6, FIELD)
        assert (info.value.code, info.value.field) == ("bad_image", FIELD)
        assert "after its IEND" in info.value.message or "bytes for" in info.value.message


def test_png_chunks_are_walked_before_pillow(image):
    data = png(image)
    ihdr_crc = data[:29] + bytes(4) + data[33:]
    with pytest.raises(InvalidInput, match="fails its CRC"):
        decode_image(ihdr_crc, HW, 10**6, FIELD)
    unknown_critical = data[:33] + chunk(b"ABCD", b"") + data[33:]
    with pytest.raises(InvalidInput, match="unknown critical chunk"):
        decode_image(unknown_critical, HW, 10**6, FIELD)
    not_letters = data[:33] + chunk(b"ab1d", b"") + data[33:]
    with pytest.raises(InvalidInput, match="not four letters"):
        decode_image(not_letters, HW, 10**6, FIELD)
    ancillary = data[:33] + chunk(b"tEXt", b"Comment\x00fine") + data[33:]
    np.testing.assert_array_equal(decode_image(ancillary, HW, 10**6, FIELD), image)


def test_a_jpeg_must_end_at_its_eoi_marker_and_stay_near_its_pixel_size(image):
    data = simplejpeg.encode_jpeg(image, quality=95)
    with pytest.raises(InvalidInput, match="EOI marker"):
        decode_image(data + b"\x00", HW, 10**6, FIELD)
    padded = data[:-2] + bytes(max_file_bytes(HW[1], HW[0])) + data[-2:]  # ends in EOI, but far too large
    with pytest.raises(InvalidInput, match="at most") as info:
        decode_image(padded, HW, 10**6, FIELD)
    assert info.value.field == FIELD and info.value.code == "bad_image"
    assert decode_image(data, HW, 10**6, FIELD).shape == (*HW, 3)


@pytest.mark.parametrize("error", [SyntaxError("broken PNG file"), IndexError("index out of range"), struct.error("unpack")])
def test_whatever_pillow_raises_is_bad_image(image, monkeypatch, error):
    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(Image, "open", broken)
    with pytest.raises(InvalidInput) as info:
        decode_image(png(image), HW, 10**6, FIELD)
    assert (info.value.code, info.value.field) == ("bad_image", FIELD)
    assert type(error).__name__ in info.value.message


def test_memory_error_is_not_turned_into_a_client_error(image, monkeypatch):
    def exhausted(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(Image, "open", exhausted)
    with pytest.raises(MemoryError):
        decode_image(png(image), HW, 10**6, FIELD)


def chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))
