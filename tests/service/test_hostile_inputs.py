"""The hostile corpus, re-run: every malformed input is a 4xx naming its field, never a 500,
and it changes nothing: the victim session's next frame equals an untouched control's.

Groups: malformed PNG/JPEG files (a corpus generated here: truncations, chunk-type and
CRC corruption, iCCP/zTXt/APNG chunks, trailing bytes), base64 without its padding,
poses out of range or far from ``ego_to_global``, numbers outside their ranges, a
float ``command``, duplicate keys; and an internal error forced with a fake, which is
a normal 500 with the usual headers on a connection that stays usable.
"""

from __future__ import annotations

import base64
import http.client
import json
import logging
import socket
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
import simplejpeg

from resworld.geometry import quaternion_wxyz
from service.decode import decode_image
from service.errors import ServiceError
from tests.service.conftest import drive, frame_json, frame_msgpack, make_settings, png_bytes, wait_ready

FIELD = "frames[0].cameras.CAM_FRONT.image"


# --------------------------------------------------------------------------- a corpus of broken files


def chunk(kind: bytes, payload: bytes, crc: int | None = None) -> bytes:
    """One PNG chunk; ``crc`` overrides the right one."""
    value = zlib.crc32(kind + payload) if crc is None else crc
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", value)


def png_chunks(png: bytes) -> list[tuple[bytes, bytes]]:
    """The (type, payload) chunks of a valid PNG."""
    out, pos = [], 8
    while pos < len(png):
        (length,) = struct.unpack(">I", png[pos : pos + 4])
        out.append((png[pos + 4 : pos + 8], png[pos + 8 : pos + 8 + length]))
        pos += 12 + length
    return out


def assemble(parts: list[bytes]) -> bytes:
    return b"\x89PNG\r\n\x1a\n" + b"".join(parts)


def png_corpus(png: bytes) -> dict[str, bytes]:
    """Malformed variants of ``png``, each of which must be refused (none is a valid image)."""
    parts = png_chunks(png)
    ihdr, idats, iend = parts[0], [p for p in parts if p[0] == b"IDAT"], parts[-1]
    assert ihdr[0] == b"IHDR" and iend[0] == b"IEND" and idats, "a plain PNG from Pillow"
    head, body, tail = chunk(*ihdr), b"".join(chunk(*p) for p in idats), chunk(*iend)
    ctl = struct.pack(">II", 1, 0)  # acTL: one frame, loop forever
    w, h = struct.unpack(">II", ihdr[1][:8])
    fctl = lambda seq: struct.pack(">IIIIIHHBB", seq, w, h, 0, 0, 1, 1, 0, 0)  # noqa: E731
    corpus = {
        # the six the hostile client found: a broken chunk type after the first IDAT ...
        "chunk_type_nul_after_idat": assemble([head, body, chunk(b"\x00\x00\x00\x00", b"x"), tail]),
        "chunk_type_binary_after_idat": assemble([head, body, chunk(b"\xff\xfe\x01\x80", b""), tail]),
        # ... a malformed iCCP or zTXt ...
        "iccp_ends_at_its_name": assemble([head, chunk(b"iCCP", b"icc\x00"), body, tail]),  # Pillow: IndexError
        "iccp_compression_method_1": assemble([head, chunk(b"iCCP", b"icc\x00\x01" + zlib.compress(b"p")), body, tail]),
        "ztxt_compression_method_5": assemble([head, chunk(b"zTXt", b"key\x00\x05" + zlib.compress(b"v")), body, tail]),
        # ... or a bad APNG sequence number
        "apng_bad_sequence": assemble(
            [head, chunk(b"acTL", ctl), chunk(b"fcTL", fctl(0)), body, chunk(b"fdAT", struct.pack(">I", 7) + idats[0][1]), tail]
        ),
        "apng_first_sequence_not_zero": assemble([head, chunk(b"acTL", ctl), chunk(b"fcTL", fctl(5)), body, tail]),
        "apng_short_fctl": assemble([head, chunk(b"acTL", ctl), chunk(b"fcTL", b"\x00\x00"), body, tail]),
        "apng_short_actl": assemble([head, chunk(b"acTL", b"\x01"), body, tail]),
        # CRC and length corruption
        "ihdr_crc": assemble([chunk(*ihdr, crc=0), body, tail]),
        "idat_crc": assemble([head, chunk(*idats[0], crc=1), *(chunk(*p) for p in idats[1:]), tail]),
        "iend_crc": assemble([head, body, chunk(b"IEND", b"", crc=2)]),
        "chunk_length_huge": assemble([head, struct.pack(">I", 0x7FFFFFF0) + b"IDAT" + idats[0][1][:64], tail]),
        "idat_bit_flips": assemble(
            [head, chunk(b"IDAT", bytes(b ^ 0x5A if i % 97 == 3 else b for i, b in enumerate(idats[0][1]))), tail]
        ),
        "idat_missing": assemble([head, tail]),
        "ihdr_interlace_5": assemble([chunk(b"IHDR", ihdr[1][:12] + b"\x05"), body, tail]),
        "ihdr_filter_7": assemble([chunk(b"IHDR", ihdr[1][:11] + b"\x07" + ihdr[1][12:]), body, tail]),
        # trailing bytes after IEND
        "trailing_byte": png + b"\x00",
        "trailing_5mb": png + bytes(5 * 1024 * 1024),
        "trailing_second_png": png + png,
    }
    for n in (9, 16, 29, 33, 41, len(png) // 2, len(png) - 13, len(png) - 1):
        corpus[f"truncated_at_{n}"] = png[:n]
    return corpus


def png_tolerated(png: bytes) -> dict[str, bytes]:
    """Damaged ancillary chunks the format lets a decoder ignore: an image or ``bad_image``, nothing else."""
    parts = png_chunks(png)
    head, rest = chunk(*parts[0]), b"".join(chunk(*p) for p in parts[1:])
    return {
        "iccp_not_zlib": assemble([head, chunk(b"iCCP", b"icc\x00\x00not zlib at all"), rest]),
        "iccp_no_separator": assemble([head, chunk(b"iCCP", b"x" * 90), rest]),
        "ztxt_not_zlib": assemble([head, chunk(b"zTXt", b"key\x00\x00garbage"), rest]),
        "ztxt_no_separator": assemble([head, chunk(b"zTXt", b"k"), rest]),
        "text_no_separator": assemble([head, chunk(b"tEXt", b"k" * 100), rest]),
    }


def jpeg_corpus(jpeg: bytes) -> dict[str, bytes]:
    """Malformed variants of ``jpeg``, each of which must be refused."""
    sof = jpeg.index(b"\xff\xc0")
    sos = jpeg.index(b"\xff\xda")
    corpus = {
        "trailing_5mb": jpeg + bytes(5 * 1024 * 1024),
        "trailing_5mb_ending_in_eoi": jpeg + bytes(5 * 1024 * 1024) + b"\xff\xd9",
        "trailing_byte": jpeg + b"\x00",
        "eoi_missing": jpeg[:-2],
        "sof_zero_height": jpeg[: sof + 5] + b"\x00\x00" + jpeg[sof + 7 :],
        "sof_bad_length": jpeg[: sof + 2] + b"\xff\xff" + jpeg[sof + 4 :],
        "sos_garbage": jpeg[: sos + 4] + bytes(range(256)) * 4 + b"\xff\xd9",
        "huffman_tables_zeroed": jpeg[:sos].replace(b"\xff\xc4", b"\xff\xc4\x00\x03\x00", 1) + jpeg[sos:],
        "unknown_marker_segment": jpeg[:2] + b"\xff\x01\x00\x00" + jpeg[2:],
    }
    for n in (3, 10, sof + 4, sos + 2, len(jpeg) // 2, len(jpeg) - 3):
        corpus[f"truncated_at_{n}"] = jpeg[:n]
    return corpus


def mutations(data: bytes, seed: int, count: int) -> Iterator[bytes]:
    """Random damage: bytes flipped, ranges cut out or repeated, anywhere in the file."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        out = bytearray(data)
        for _ in range(int(rng.integers(1, 4))):
            at = int(rng.integers(0, len(out)))
            kind = int(rng.integers(0, 3))
            if kind == 0:
                out[at] ^= int(rng.integers(1, 256))
            elif kind == 1:
                del out[at : at + int(rng.integers(1, 64))]
            else:
                out[at:at] = out[at : at + int(rng.integers(1, 64))]
        yield bytes(out)


HW = (96, 256)
_RNG = np.random.default_rng(0)
IMAGE = _RNG.integers(0, 256, (*HW, 3), dtype=np.uint8)
PNG = png_bytes(IMAGE)
JPEG = simplejpeg.encode_jpeg(IMAGE, quality=90)


def outcome(data: bytes) -> str:
    """``ok`` for a decoded (H, W, 3) image, else the 4xx code; anything else fails the test."""
    try:
        pixels = decode_image(data, HW, 10**6, FIELD)
    except ServiceError as exc:
        assert exc.status < 500 and exc.field == FIELD, exc
        return exc.code
    assert pixels.shape == (*HW, 3) and pixels.dtype == np.uint8
    return "ok"


@pytest.mark.parametrize("name", sorted(png_corpus(PNG)))
def test_every_broken_png_is_bad_image(name):
    assert outcome(png_corpus(PNG)[name]) == "bad_image"


@pytest.mark.parametrize("name", sorted(jpeg_corpus(JPEG)))
def test_every_broken_jpeg_is_bad_image(name):
    assert outcome(jpeg_corpus(JPEG)[name]) == "bad_image"


@pytest.mark.parametrize("name", sorted(png_tolerated(PNG)))
def test_damaged_ancillary_png_chunks_are_an_image_or_bad_image(name):
    assert outcome(png_tolerated(PNG)[name]) in ("ok", "bad_image")


@pytest.mark.parametrize("kind, data", [("png", PNG), ("jpeg", JPEG)])
def test_random_damage_is_a_4xx_or_an_image(kind, data):
    """Fuzz: whatever the damage, the decoder answers an image or a client error, never raises otherwise."""
    codes = {outcome(bad) for bad in mutations(data, seed=len(kind), count=300)}
    assert codes <= {"ok", "bad_image", "wrong_image_size", "too_many_pixels"}, codes
    assert "bad_image" in codes


def test_the_corpus_starts_from_valid_files():
    assert outcome(PNG) == "ok" and outcome(JPEG) == "ok"
    assert np.array_equal(decode_image(PNG, HW, 10**6, FIELD), IMAGE)


# --------------------------------------------------------------------------- through the service


@pytest.fixture(scope="module")
def service(warp_model):
    """A started app on the tiny export (module scope: one model load for the whole corpus)."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(make_settings(warp_model.model_dir))) as client:
        wait_ready(client)
        yield client


@pytest.fixture(scope="module")
def frames(warp_model):
    return drive(warp_model.cfg, [0.0, 0.5], seed=7)


_COUNTER = iter(range(10**6))


def post(client, body: Any, binary: bool = False):
    if isinstance(body, (bytes, str)):
        content = body
    else:
        content = msgpack.packb(body, use_bin_type=True) if binary else json.dumps(body)
    kind = "application/msgpack" if binary else "application/json"
    return client.post("/v1/plan", content=content, headers={"Content-Type": kind})


def plan_of(reply) -> dict[str, Any]:
    """What must be equal between victim and control: the plans and the history used."""
    assert reply.status_code == 200, reply.text
    result = reply.json()["results"][0]
    return {k: result[k] for k in ("timestamp", "command", "prior_waypoints", "final_waypoints", "history")}


def assert_refused_and_harmless(
    client, warp_model, frames, hostile: Callable[[str], Any], status: int, code: str, field: str | None, binary: bool = False
) -> None:
    """``hostile(session_id)`` (a body) is refused with ``status``/``code``/``field``, and the victim
    session then plans its next frame exactly as a control session that never saw it."""
    n = next(_COUNTER)
    victim, control = f"victim-{n}", f"control-{n}"
    cams = warp_model.cameras
    for sid in (victim, control):
        assert post(client, {"frames": [frame_json(frames[0], cams, session_id=sid)]}).status_code == 200
    reply = post(client, hostile(victim), binary)
    assert reply.status_code == status, reply.text
    assert reply.json()["error"]["code"] == code, reply.text
    assert reply.json()["error"]["field"] == field, reply.text
    assert reply.headers["x-request-id"] and "x-replica-id" in reply.headers
    plans = [plan_of(post(client, {"frames": [frame_json(frames[1], cams, session_id=sid)]})) for sid in (victim, control)]
    assert plans[0] == plans[1]
    assert plans[0]["history"]["frames"][1]["timestamp"] == frames[0].timestamp  # the hostile frame left no trace


def with_image(warp_model, frames, data: bytes | str, camera: str = "CAM_FRONT") -> Callable[[str], Any]:
    def body(sid: str) -> Any:
        frame = frame_json(frames[1], warp_model.cameras, session_id=sid)
        frame["cameras"][camera]["image"] = data if isinstance(data, str) else base64.b64encode(data).decode()
        return {"frames": [frame]}

    return body


HOSTILE_FILES = {
    **{f"png_{k}": v for k, v in png_corpus(PNG).items() if k in (
        "chunk_type_nul_after_idat", "iccp_ends_at_its_name", "ztxt_compression_method_5", "apng_bad_sequence", "apng_first_sequence_not_zero",
        "ihdr_crc", "trailing_5mb", "truncated_at_41",
    )},
    **{f"jpeg_{k}": v for k, v in jpeg_corpus(JPEG).items() if k in ("trailing_5mb_ending_in_eoi", "sos_garbage", "eoi_missing")},
}


@pytest.mark.parametrize("name", sorted(HOSTILE_FILES))
def test_a_broken_image_is_422_naming_the_camera(service, warp_model, frames, name):
    camera = warp_model.cameras[-1]
    assert (warp_model.cfg.image.height, warp_model.cfg.image.width) == HW, "the corpus is built at the model's input size"
    data = HOSTILE_FILES[name]
    assert_refused_and_harmless(
        service, warp_model, frames, with_image(warp_model, frames, data, camera), 422, "bad_image", f"frames[0].cameras.{camera}.image"
    )


def test_base64_needs_its_padding_and_every_character(service, warp_model, frames):
    png = frames[1].pngs[0]
    padded = base64.b64encode(png + b"!" * (3 - len(png) % 3 if len(png) % 3 else 1)).decode()
    assert padded.endswith("=")
    full = base64.b64encode(png).decode()
    for text in (padded.rstrip("="), full[:-1], full + "=", full[:10] + " " + full[11:]):
        assert_refused_and_harmless(service, warp_model, frames, with_image(warp_model, frames, text), 422, "bad_image", FIELD)


def test_url_safe_base64_with_padding_is_accepted(service, warp_model, frames):
    body = with_image(warp_model, frames, base64.urlsafe_b64encode(frames[1].pngs[0]).decode())("urlsafe")
    assert post(service, body).status_code == 200


def logged_pose(f) -> dict[str, list[float]]:
    return {"translation": f.pose[:3, 3].tolist(), "rotation": quaternion_wxyz(f.pose[:3, :3]).tolist()}


def with_frame(warp_model, frames, change: Callable[[dict], None], binary: bool = False) -> Callable[[str], Any]:
    def body(sid: str) -> Any:
        build = frame_msgpack if binary else frame_json
        frame = build(frames[1], warp_model.cameras, session_id=sid)
        change(frame)
        return {"frames": [frame]}

    return body


def set_translation(offset: list[float] | None = None, value: list[float] | None = None):
    def change(frame: dict) -> None:
        pose = {"translation": list(frame["ego_to_global"][i][3] for i in range(3)), "rotation": None}
        rot = np.asarray(frame["ego_to_global"])[:3, :3]
        pose["rotation"] = quaternion_wxyz(rot).tolist()
        if value is not None:
            pose["translation"] = value
        if offset is not None:
            pose["translation"] = [a + b for a, b in zip(pose["translation"], offset)]
        frame["can_bus_pose"] = pose

    return change


def turned(degrees: float):
    def change(frame: dict) -> None:
        set_translation()(frame)
        r = np.asarray(frame["ego_to_global"])[:3, :3]
        a = np.radians(degrees)
        yaw = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        frame["can_bus_pose"]["rotation"] = quaternion_wxyz(r @ yaw).tolist()

    return change


POSES = {
    "translation_1e38": (set_translation(value=[1e38, 0.0, 0.0]), "translation"),
    "translation_plus_1e300": (set_translation(value=[1e300, 1e300, 1e300]), "translation"),
    "translation_minus_1e300": (set_translation(value=[-1e300, 0.0, 0.0]), "translation"),
    "translation_100_km_off": (set_translation(offset=[100_000.0, 0.0, 0.0]), "translation"),
    "translation_6_m_off": (set_translation(offset=[0.0, 6.0, 0.0]), "translation"),
    "rotation_30_degrees_off": (turned(30.0), "rotation"),
    "rotation_not_unit": (lambda f: (set_translation()(f), f["can_bus_pose"].update(rotation=[2.0, 0.0, 0.0, 0.0])), "rotation"),
}


@pytest.mark.parametrize("name", sorted(POSES))
def test_a_can_bus_pose_out_of_range_or_far_from_the_pose_is_bad_pose(service, warp_model, frames, name):
    change, part = POSES[name]
    body = with_frame(warp_model, frames, change)
    assert_refused_and_harmless(service, warp_model, frames, body, 422, "bad_pose", f"frames[0].can_bus_pose.{part}")


def test_a_can_bus_pose_that_agrees_with_the_pose_is_accepted(service, warp_model, frames):
    for offset in ([0.0, 0.0, 0.0], [3.0, 2.0, 0.5]):
        body = with_frame(warp_model, frames, set_translation(offset=offset))(f"agrees-{offset[0]}")
        assert post(service, body).status_code == 200
    assert post(service, with_frame(warp_model, frames, turned(3.0))("agrees-turned")).status_code == 200


def cam(frame: dict) -> dict:
    return frame["cameras"]["CAM_FRONT"]


def scaled_post_rot(det: float):
    """post_rot with |det| = ``det`` (the depth row stays 1)."""

    def change(frame: dict) -> None:
        s = det**0.5
        cam(frame)["post_rot"] = [[s, 0.0, 0.0], [0.0, s, 0.0], [0.0, 0.0, 1.0]]

    return change


CAMERA = "frames[0].cameras.CAM_FRONT"
NUMBERS = {
    "fx_1e-300": (lambda f: cam(f)["intrinsics"][0].__setitem__(0, 1e-300), "bad_intrinsics", f"{CAMERA}.intrinsics"),
    "fy_tiny": (lambda f: cam(f)["intrinsics"][1].__setitem__(1, 0.5), "bad_intrinsics", f"{CAMERA}.intrinsics"),
    "fx_huge_on_the_input": (lambda f: cam(f)["intrinsics"][0].__setitem__(0, 9e4), "bad_intrinsics", f"{CAMERA}.intrinsics"),
    "cx_far_outside": (lambda f: cam(f)["intrinsics"][0].__setitem__(2, 9e4), "bad_intrinsics", f"{CAMERA}.intrinsics"),
    "post_rot_det_1e-9": (scaled_post_rot(1e-9), "bad_augmentation", f"{CAMERA}.post_rot"),
    "post_rot_det_1e5": (scaled_post_rot(1e5), "bad_augmentation", f"{CAMERA}.post_rot"),
    "timestamp_1e11": (lambda f: f.__setitem__("timestamp", 1e11), "bad_timestamp", "frames[0].timestamp"),
    "speed_1e3": (lambda f: f["ego_status"].__setitem__(6, 1e3), "bad_ego_status", "frames[0].ego_status"),
    "ego_position_1e8": (lambda f: f["ego_to_global"][0].__setitem__(3, 1e8), "bad_pose", "frames[0].ego_to_global"),
    "camera_offset_1e3": (lambda f: cam(f)["cam_to_ego"][2].__setitem__(3, 1e3), "bad_pose", f"{CAMERA}.cam_to_ego"),
}


@pytest.mark.parametrize("name", sorted(NUMBERS))
def test_a_number_outside_its_range_is_refused(service, warp_model, frames, name):
    change, code, field = NUMBERS[name]
    assert_refused_and_harmless(service, warp_model, frames, with_frame(warp_model, frames, change), 422, code, field)


@pytest.mark.parametrize("binary", [False, True], ids=["json", "msgpack"])
@pytest.mark.parametrize("command", [0.0, 1.0, 2.0])
def test_a_float_command_is_refused(service, warp_model, frames, command, binary):
    change = lambda f: f.__setitem__("command", command)  # noqa: E731
    assert_refused_and_harmless(
        service, warp_model, frames, with_frame(warp_model, frames, change, binary), 422, "unknown_command", "frames[0].command", binary
    )


def test_a_duplicate_json_key_is_refused(service, warp_model, frames):
    def body(sid: str) -> str:
        text = json.dumps({"frames": [frame_json(frames[1], warp_model.cameras, session_id=sid)]})
        return text.replace('"command": ', '"command": 0, "command": ', 1)

    assert_refused_and_harmless(service, warp_model, frames, body, 400, "duplicate_key", "command")


def test_a_duplicate_msgpack_key_is_refused(service, warp_model, frames):
    def body(sid: str) -> bytes:
        frame = frame_msgpack(frames[1], warp_model.cameras, session_id=sid)
        packer = msgpack.Packer(use_bin_type=True)
        return packer.pack_map_pairs([("frames", [frame]), ("all_modes", False), ("all_modes", True)])

    assert_refused_and_harmless(service, warp_model, frames, body, 400, "duplicate_key", "all_modes", binary=True)


# --------------------------------------------------------------------------- an internal error


class RequestIdRecords(logging.Handler):
    """Keeps the records of ``resworld.*`` with the request id the filter puts on them."""

    def __init__(self) -> None:
        from service.app import RequestIdFilter

        super().__init__(logging.DEBUG)
        self.addFilter(RequestIdFilter())
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture
def exploding_server(warp_model, monkeypatch):
    """A real uvicorn on loopback whose readiness probe raises (a fake: nothing real reaches that state)."""
    import uvicorn

    from service.app import create_app
    from service.planner import PlanService

    app = create_app(make_settings(warp_model.model_dir))
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    # log_config=None: uvicorn's own loggers propagate to the root logger, so the records below include theirs
    config = uvicorn.Config(app, log_level="warning", lifespan="on", log_config=None)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.started, "uvicorn did not start"

    def boom(self: PlanService) -> Any:
        raise RuntimeError("forced for the test")

    monkeypatch.setattr(PlanService, "readiness", boom)
    handler = RequestIdRecords()
    logging.getLogger().addHandler(handler)
    try:
        yield sock.getsockname()[1], handler
    finally:
        logging.getLogger().removeHandler(handler)
        server.should_exit = True
        thread.join(30)
        sock.close()


def test_an_internal_error_is_a_normal_500_on_a_connection_that_stays_usable(exploding_server):
    port, logs = exploding_server
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request("GET", "/readyz", headers={"X-Request-ID": "boom-1"})
    reply = conn.getresponse()
    body = json.loads(reply.read())
    assert reply.status == 500 and body["error"]["code"] == "internal"
    assert "Traceback" not in json.dumps(body) and "forced" not in json.dumps(body)
    assert reply.getheader("X-Request-ID") == "boom-1" and reply.getheader("X-Replica-Id") is not None
    assert not reply.will_close
    sock = conn.sock
    conn.request("GET", "/healthz", headers={"X-Request-ID": "after-1"})  # the same kept-alive connection
    again = conn.getresponse()
    assert again.status == 200 and again.getheader("X-Request-ID") == "after-1"
    again.read()
    assert conn.sock is sock, "the server closed the connection after the 500"
    conn.close()
    tracebacks = [r for r in logs.records if r.exc_info]
    assert len(tracebacks) == 1, [r.getMessage() for r in tracebacks]
    assert tracebacks[0].request_id == "boom-1"
    errors = [r for r in logs.records if r.levelno >= logging.ERROR]
    assert errors and all(r.request_id == "boom-1" for r in errors)


def test_the_json_skeleton_keeps_every_key():
    from service.body import SKELETON_MAX_STRINGS, json_skeleton

    long = "A" * 4000
    body = json.dumps({"image": long, "k\"q": "a\\", "other": long, "n": [1.5, {"x": "y"}]}).encode()
    skeleton = json_skeleton(body)
    assert len(skeleton) < 200
    parsed = json.loads(skeleton)
    assert list(parsed) == ["image", "k\"q", "other", "n"] and parsed["k\"q"] == "a\\" and parsed["n"] == [1.5, {"x": "y"}]
    assert parsed["image"] != parsed["other"]  # unique stand-ins: two long keys never become one
    many = json.dumps(["s"] * (SKELETON_MAX_STRINGS + 1)).encode()
    assert json_skeleton(many) is many
    assert json_skeleton(b'{"open": "never closed') == b'{"open": "never closed'


def test_a_duplicate_key_after_an_image_is_found(service, warp_model, frames):
    frame = frame_json(frames[1], warp_model.cameras, session_id="dup-late")
    text = json.dumps({"frames": [frame]})
    text = text[:-1] + ', "all_modes": false, "all_modes": true}'
    reply = post(service, text)
    assert reply.status_code == 400 and reply.json()["error"] == {
        "code": "duplicate_key", "message": reply.json()["error"]["message"], "field": "all_modes"
    }
