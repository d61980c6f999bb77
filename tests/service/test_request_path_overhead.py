"""The request path's fast implementations give what their reference paths give.

Each step of ``resworld bench overhead`` is a setting (``service/settings.py``); here
the fast and the reference path of each step meet the same inputs: equal frames and
digests, the same error (code, field, message) for every bad frame, equal replies
through a real app. Nothing here times anything.
"""

from __future__ import annotations

import asyncio
import base64
import copy
import io
import json
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from PIL import Image

from service import body as body_module
from service.errors import ServiceError
from service.schemas import PlanFrame, PlanRequest, StreamFrame
from service.validation import CheckedCalibrations, InputSpec, PrepareOptions, fast_frame_digest, frame_digest, plausible_cameras, prepare_frame, stacked_calibration

CAMS = ("CAM_A", "CAM_B", "CAM_C")
HW = (8, 12)
SPEC = InputSpec(CAMS, HW, 10_000)
K = [[10.0, 0.0, 6.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]]
FAST, REFERENCE = PrepareOptions(), PrepareOptions(vectorised_checks=False, fast_digest=False)
SHIPPED = Path(__file__).resolve().parents[2] / "weights" / "tiny-export"


def png(value: int) -> str:
    buf = io.BytesIO()
    Image.fromarray(np.full((*HW, 3), value, np.uint8)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def yaw_pose(yaw: float, x: float = 1.0) -> list[list[float]]:
    c, s = np.cos(yaw), np.sin(yaw)
    return [[c, -s, 0.0, x], [s, c, 0.0, 0.5], [0.0, 0.0, 1.0, 1.6], [0.0, 0.0, 0.0, 1.0]]


def frame(**changes) -> dict:
    f = {
        "session_id": "s",
        "timestamp": 1.5,
        "command": "left",
        "ego_to_global": yaw_pose(0.3, 100.0),
        "ego_status": [0.1, 0.0, 0.0, 0.0, 0.0, 0.05, 8.0, 0.1, 0.0],
        "cameras": {
            c: {"image": png(10 * i), "intrinsics": K, "cam_to_ego": yaw_pose(0.7 * i),
                "post_rot": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "post_tran": [0.5, -0.25, 0.0]}
            for i, c in enumerate(CAMS)
        },
    }
    f.update(changes)
    return f


def parsed(f: dict, model=PlanFrame):
    return model.model_validate_json(json.dumps(f))


def outcome(f: dict, options: PrepareOptions):
    """What prepare_frame makes of ``f``: the frame's arrays and digest, or the error it raises."""
    try:
        p = prepare_frame(parsed(f), SPEC, "frames[0]", options=options)
    except ServiceError as exc:
        return ("error", exc.code, exc.field, exc.message, exc.status)
    out = p.frame
    arrays = {k: getattr(out, k) for k in ("images", "intrinsics", "cam_to_ego", "post_rot", "post_tran", "ego_to_global", "can_bus_row")}
    return ("ok", out.timestamp, out.command, {k: (v.dtype, v.shape, v.tobytes()) for k, v in arrays.items()}, p.digest)


def cam(f: dict, name: str, **changes) -> dict:
    f = copy.deepcopy(f)
    f["cameras"][name].update(changes)
    return f


def bad_frames() -> dict[str, dict]:
    f = frame()
    k = np.array(K)
    nonrigid = np.array(yaw_pose(0.2))
    nonrigid[0, 0] *= 1.01
    cases = {
        "negative focal": cam(f, "CAM_B", intrinsics=(k * [[-1, 1, 1], [1, 1, 1], [1, 1, 1]]).tolist()),
        "skew": cam(f, "CAM_A", intrinsics=[[10.0, 0.1, 6.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]]),
        "k22": cam(f, "CAM_C", intrinsics=[[10.0, 0.0, 6.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.5]]),
        "huge focal": cam(f, "CAM_A", intrinsics=[[1e6, 0.0, 6.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]]),
        "far principal": cam(f, "CAM_B", intrinsics=[[10.0, 0.0, 2e5], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]]),
        "principal off the input image": cam(f, "CAM_B", intrinsics=[[10.0, 0.0, 40.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]]),
        "focal too short on the input image": cam(f, "CAM_C", intrinsics=[[0.2, 0.0, 6.0], [0.0, 0.2, 4.0], [0.0, 0.0, 1.0]]),
        "camera far away": cam(f, "CAM_B", cam_to_ego=yaw_pose(0.1, 500.0)),
        "non-rigid camera": cam(f, "CAM_C", cam_to_ego=nonrigid.tolist()),
        "last row": cam(f, "CAM_A", cam_to_ego=[*yaw_pose(0.1)[:3], [0.0, 0.0, 0.1, 1.0]]),
        "post_rot entry": cam(f, "CAM_B", post_rot=[[2e3, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
        "singular post_rot": cam(f, "CAM_A", post_rot=[[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
        "post_tran": cam(f, "CAM_C", post_tran=[2e5, 0.0, 0.0]),
        "bad image": cam(f, "CAM_B", image=base64.b64encode(b"not an image at all").decode()),
        "wrong image size": cam(f, "CAM_A", image=base64.b64encode(_png_of((4, 4))).decode()),
        "bad pose": frame(ego_to_global=[*yaw_pose(0.1)[:3], [0.0, 1.0, 0.0, 1.0]]),
        "missing camera": {**f, "cameras": {c: v for c, v in f["cameras"].items() if c != "CAM_B"}},
    }
    # two problems: the first camera in the model's order is named, whichever check it fails
    two = cam(f, "CAM_A", image=base64.b64encode(b"garbage").decode())
    cases["bad image before bad intrinsics"] = cam(two, "CAM_C", intrinsics=[[10.0, 0.1, 6.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]])
    three = cam(f, "CAM_C", image=base64.b64encode(b"garbage").decode())
    cases["bad intrinsics before bad image"] = cam(three, "CAM_B", intrinsics=[[10.0, 0.1, 6.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]])
    return cases


def _png_of(hw: tuple[int, int]) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.zeros((*hw, 3), np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def test_a_good_frame_is_the_same_through_both_paths():
    fast, ref = outcome(frame(), FAST), outcome(frame(), REFERENCE)
    assert fast[0] == "ok", fast
    assert fast == ref


def test_the_vectorised_checks_pass_good_frames_and_stop_bad_numbers():
    """Else the comparisons here would be of the reference path with itself."""
    assert plausible_cameras(stacked_calibration(parsed(frame()), SPEC), SPEC)
    for name, f in bad_frames().items():
        if name in ("bad image", "wrong image size", "bad pose", "missing camera", "bad image before bad intrinsics"):
            continue  # images and frame-level checks are not theirs
        assert not plausible_cameras(stacked_calibration(parsed(f), SPEC), SPEC), name


@pytest.mark.parametrize("name", list(bad_frames()))
def test_a_bad_frame_gets_the_same_error_through_both_paths(name):
    f = bad_frames()[name]
    fast, ref = outcome(f, FAST), outcome(f, REFERENCE)
    assert ref[0] == "error", f"{name}: the reference accepted it"
    assert fast == ref


def test_a_value_on_a_bound_is_decided_by_the_reference_checks():
    # |det(post_rot)| exactly at its lower bound 1e-4 (a resize by 0.01 per axis): accepted, as before
    at = cam(frame(), "CAM_B", post_rot=[[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 1.0]],
             intrinsics=[[1000.0, 0.0, 600.0], [0.0, 1000.0, 400.0], [0.0, 0.0, 1.0]], post_tran=[0.0, 0.0, 0.0])
    fast, ref = outcome(at, FAST), outcome(at, REFERENCE)
    assert ref[0] == "ok" and fast == ref


def test_only_one_step_on_gives_the_same_frame_too():
    f = frame()
    ref = outcome(f, REFERENCE)
    assert outcome(f, PrepareOptions(vectorised_checks=True, fast_digest=False)) == ref
    assert outcome(f, PrepareOptions(vectorised_checks=False, fast_digest=True)) == ref


def test_the_fast_digest_equals_the_generic_walk():
    raw = frame()
    raw["cameras"]["CAM_B"] = {**raw["cameras"]["CAM_B"], "image": None,
                              "pixels": {"shape": [*HW, 3], "data": base64.b64encode(bytes(HW[0] * HW[1] * 3)).decode()}}
    variants = {
        "full": frame(),
        "defaults": {k: v for k, v in frame().items() if k != "ego_status"} | {
            "cameras": {c: {"image": png(i), "intrinsics": K, "cam_to_ego": yaw_pose(0.0)} for i, c in enumerate(CAMS)}},
        "int command and integer entries": frame(command=1, timestamp=3, ego_to_global=[[1, 0, 0, 5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        "reset and can_bus_pose": frame(reset=True, can_bus_pose={"translation": [100.0, 0.5, 1.6], "rotation": [1.0, 0.0, 0.0, 0.0]}),
        "raw pixels": raw,
    }
    digests = set()
    for name, f in variants.items():
        pf = parsed(f)
        assert fast_frame_digest(pf) == frame_digest(pf), name
        digests.add(frame_digest(pf))
        stream = parsed({k: v for k, v in f.items() if k != "session_id"} | {"all_modes": True}, StreamFrame)
        assert fast_frame_digest(stream) == frame_digest(stream) == frame_digest(pf), name  # address fields are no content
    assert len(digests) == len(variants)


def test_a_frame_model_with_other_fields_takes_the_generic_walk():
    class Tagged(PlanFrame):
        tag: str = "x"

    f = Tagged.model_validate_json(json.dumps(frame()))
    assert fast_frame_digest(f) == frame_digest(f) != frame_digest(parsed(frame()))


# --------------------------------------------------------------------------- msgpack parsed on the loop


def test_msgpack_under_the_inline_limit_is_parsed_on_the_loop_and_over_it_on_a_thread(monkeypatch):
    from service.schemas import plan_request_model

    data = msgpack.packb({"frames": [{**frame(), "cameras": {}}]}, use_bin_type=True)
    model = plan_request_model(4)
    hops = []
    original = asyncio.to_thread

    async def counted(fn, *args):
        hops.append(fn)
        return await original(fn, *args)

    monkeypatch.setattr(body_module.asyncio, "to_thread", counted)
    on_loop = asyncio.run(body_module.parse_off_loop(model, data, True, msgpack_inline_bytes=len(data)))
    assert hops == []
    on_thread = asyncio.run(body_module.parse_off_loop(model, data, True, msgpack_inline_bytes=len(data) - 1))
    assert len(hops) == 1 and on_thread == on_loop


# --------------------------------------------------------------------------- a real app, each path


def _world_requests(count: int, session_id: str) -> list[dict]:
    from clients.sdk import frame_from_world
    from resworld_data.world import RenderConfig, Scene
    from resworld_runtime.manifest import Manifest

    m = Manifest.load(SHIPPED, verify=False)
    scene = Scene.generate((0, 7), duration_s=(count - 1) * 0.5 + 1e-6)
    frames = list(scene.frames("keyframe", RenderConfig(height=m.image_height, width=m.image_width)))[:count]
    return [PlanRequest(frames=[frame_from_world(f, session_id=session_id)]).model_dump() for f in frames]


def _without_timing(reply: dict) -> dict:
    for r in reply["results"]:
        r.pop("timing")
    return reply


def test_the_shipped_and_the_reference_request_paths_answer_alike(client_factory):
    """The same frames through an app with every fast path on (the defaults) and one with all off: equal replies,
    equal replays of a re-sent frame, the same error for a bad frame."""
    from bench.overhead import REFERENCE  # every fast path off: the first step of `resworld bench overhead`

    apps = {"shipped": client_factory(SHIPPED), "reference": client_factory(SHIPPED, **REFERENCE)}
    requests = _world_requests(3, "same")
    bad = copy.deepcopy(requests[0])
    bad["frames"][0]["cameras"]["CAM_BACK"]["image"] = b"\xff\xd8\xff not a jpeg"
    bad["frames"][0]["session_id"] = "bad"
    # the last frame's timestamp with other content: not a re-send but a stale frame (409)
    other = copy.deepcopy(requests[-1])
    other["frames"][0]["command"] = "right" if other["frames"][0]["command"] != "right" else "left"
    replies: dict[str, list] = {name: [] for name in apps}
    headers = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
    for name, client in apps.items():
        for req in [*requests, requests[-1]]:  # the last one re-sent: a replay
            r = client.post("/v1/plan", content=msgpack.packb(req, use_bin_type=True), headers=headers)
            assert r.status_code == 200, r.text
            replies[name].append(_without_timing(msgpack.unpackb(r.content)))
        for req in (other, bad):
            r = client.post("/v1/plan", content=msgpack.packb(req, use_bin_type=True), headers=headers)
            replies[name].append((r.status_code, r.json()))
    assert replies["shipped"][-3]["results"][0]["replay"] is True
    assert replies["shipped"][-2][0] == 409
    assert replies["shipped"][-1][0] == 422 and replies["shipped"][-1][1]["error"]["field"] == "frames[0].cameras.CAM_BACK.image"
    assert replies["shipped"] == replies["reference"]


# --------------------------------------------------------------------------- the digest while the engine runs


def test_the_digest_is_left_to_its_first_read_and_equals_the_one_computed_while_decoding(monkeypatch):
    from service import validation

    calls = []
    real = validation.fast_frame_digest
    monkeypatch.setattr(validation, "fast_frame_digest", lambda f: calls.append(f) or real(f))
    late = prepare_frame(parsed(frame()), SPEC, "frames[0]", options=PrepareOptions(digest_while_running=True))
    assert calls == []  # not computed while decoding
    now = prepare_frame(parsed(frame()), SPEC, "frames[0]", options=PrepareOptions(digest_while_running=False))
    assert len(calls) == 1
    assert late.digest == now.digest == frame_digest(parsed(frame()))
    assert late.digest == now.digest and len(calls) == 2  # computed once, on the first read


def test_work_given_to_the_engine_runs_while_the_job_is_queued_and_an_error_in_it_cancels_the_job():
    from resworld_runtime.loader import RuntimeOptions, load_model
    from service.engine import Engine, PlanJob

    engine = Engine(load_model(SHIPPED, RuntimeOptions(intra_op_threads=1)), max_batch_size=1)
    engine.start()
    assert engine.idle  # started, nothing to do yet
    try:
        job = lambda t: PlanJob(engine.dummy_frame(t), [None] * (engine.num_frames - 1))  # noqa: E731
        alone = asyncio.run(engine.submit(job(0.0), 30.0))
        seen = []

        async def beside():
            return await engine.submit(job(0.0), 30.0, while_queued=lambda: seen.append(engine.queue_depth))

        out = asyncio.run(beside())
        assert len(seen) == 1  # ran once, after the job was queued (it may already have been taken)
        assert np.array_equal(out.final_trajectory, alone.final_trajectory)

        def broken():
            raise RuntimeError("while queued")

        with pytest.raises(RuntimeError, match="while queued"):
            asyncio.run(engine.submit(job(1.0), 30.0, while_queued=broken))
        again = asyncio.run(engine.submit(job(0.0), 30.0))  # the engine goes on
        assert np.array_equal(again.final_trajectory, alone.final_trajectory)
    finally:
        engine.stop()
    assert engine.idle  # stopped: nothing queued, nothing running


# --------------------------------------------------------------------------- cameras decoded by two threads


def _planner(**settings):
    from resworld_runtime.manifest import Manifest
    from service.planner import PlanService
    from service.settings import Settings

    return PlanService(Settings(model_dir=SHIPPED, **settings), Manifest.load(SHIPPED, verify=False))


def test_cameras_decoded_by_the_loop_and_a_helper_are_those_decoded_in_order():
    planner = _planner(inline_decode_threads=2)
    try:
        decoded = []
        out = planner._inline_map(lambda name: decoded.append(name) or name.lower(), list(CAMS) * 4)
        assert out == [c.lower() for c in CAMS] * 4 and sorted(decoded) == sorted(list(CAMS) * 4)  # each once, in order

        def fail_some(name: str) -> str:
            if name in ("CAM_B", "CAM_C"):
                raise ValueError(name)
            return name

        for _ in range(20):  # whichever thread meets which camera first: the first in camera order is raised
            with pytest.raises(ValueError, match="CAM_B"):
                planner._inline_map(fail_some, CAMS)
    finally:
        planner.close()


def _raw_frame() -> dict:
    f = frame()
    pixels = {"shape": [*HW, 3], "dtype": "uint8", "data": base64.b64encode(bytes(HW[0] * HW[1] * 3)).decode()}
    for c in f["cameras"].values():
        del c["image"]
        c["pixels"] = pixels
    return f


def test_helpers_decode_only_encoded_images_and_only_while_the_engine_is_idle():
    from types import SimpleNamespace

    jpeg = [("s", PlanFrame.model_validate(_world_requests(1, "s")[0]["frames"][0]), "frames[0]")]
    raw = [("s", parsed(_raw_frame()), "frames[0]")]
    planner, alone = _planner(inline_decode_threads=2), _planner(inline_decode_threads=1)
    try:
        assert not planner._decode_helpers_pay(jpeg)  # no engine yet
        planner.engine = alone.engine = SimpleNamespace(idle=True)
        assert planner._decode_helpers_pay(jpeg)
        assert not planner._decode_helpers_pay(raw)  # raw pixels are a copy: the loop alone
        assert not alone._decode_helpers_pay(jpeg)
        planner.engine = SimpleNamespace(idle=False)  # a batch running: the cores are taken
        assert not planner._decode_helpers_pay(jpeg)
        planner.engine = SimpleNamespace(idle=True)
        with planner.gate.admit(), planner.gate.admit():  # another request in flight beside this one
            assert not planner._decode_helpers_pay(jpeg)
        with planner.gate.admit():  # this one alone
            assert planner._decode_helpers_pay(jpeg)
    finally:
        planner.engine = alone.engine = None
        planner.close()
        alone.close()


def test_an_inline_frame_decoded_by_two_threads_equals_one_decoded_by_the_loop_alone():
    f = PlanFrame.model_validate(_world_requests(1, "s")[0]["frames"][0])
    planners = {n: _planner(inline_decode_threads=n) for n in (1, 2)}
    try:
        got = {n: asyncio.run(p._decode([("s", f, "frames[0]")], time.perf_counter() + 30.0))[0] for n, p in planners.items()}
    finally:
        for p in planners.values():
            p.close()
    assert got[1].frame.images.tobytes() == got[2].frame.images.tobytes()
    assert got[1].digest == got[2].digest


# --------------------------------------------------------------------------- a calibration checked once


def test_a_calibration_that_passed_is_not_checked_again_until_a_bit_of_it_changes(monkeypatch):
    from service import validation

    checks = []
    real = validation.plausible_cameras
    monkeypatch.setattr(validation, "plausible_cameras", lambda c, s: checks.append(1) or real(c, s))
    checked = CheckedCalibrations(2)
    prepare = lambda f: prepare_frame(parsed(f), SPEC, "frames[0]", options=FAST, checked=checked)  # noqa: E731
    first = prepare(frame())
    assert len(checks) == 1 and len(checked) == 1
    second = prepare(frame(timestamp=2.0))  # the same cameras
    assert len(checks) == 1
    assert second.frame.intrinsics.tobytes() == first.frame.intrinsics.tobytes()
    assert second.frame.intrinsics is not first.frame.intrinsics  # every frame its own arrays
    signed = cam(frame(), "CAM_A", post_tran=[0.5, -0.25, -0.0])  # equal as numbers, not bit for bit
    prepare(signed)
    assert len(checks) == 2 and len(checked) == 2
    prepare(cam(frame(), "CAM_B", post_tran=[0.5, -0.5, 0.0]))
    assert len(checks) == 3 and len(checked) == 2  # bounded: the oldest is forgotten
    prepare(frame())
    assert len(checks) == 4


def test_a_bad_calibration_is_never_remembered_and_gets_its_error_every_time():
    checked = CheckedCalibrations(8)
    for name, f in bad_frames().items():
        for _ in range(2):
            try:
                prepare_frame(parsed(f), SPEC, "frames[0]", options=FAST, checked=checked)
            except ServiceError as exc:
                got = ("error", exc.code, exc.field, exc.message, exc.status)
            else:
                got = None
            assert got == outcome(f, REFERENCE), name
    # the only calibration remembered is the good one the bad images came with
    assert len(checked) == 1
    assert checked.plausible(stacked_calibration(parsed(frame()), SPEC), SPEC)


# --------------------------------------------------------------------------- decoding into the stack


@pytest.mark.parametrize("kind", ["jpeg", "png", "raw"])
def test_an_image_decoded_into_its_slot_equals_one_decoded_on_its_own(kind):
    from service.decode import decode_image, raw_pixels

    pixels = np.random.default_rng(3).integers(0, 255, (*HW, 3), dtype=np.uint8)
    out = np.full((*HW, 3), 7, np.uint8)
    if kind == "raw":
        alone = raw_pixels([*HW, 3], pixels.tobytes(), HW, 10_000, "f")
        into = raw_pixels([*HW, 3], pixels.tobytes(), HW, 10_000, "f", out)
    else:
        buf = io.BytesIO()
        Image.fromarray(pixels).save(buf, format=kind.upper(), **({"quality": 90} if kind == "jpeg" else {}))
        alone = decode_image(buf.getvalue(), HW, 10_000, "f")
        into = decode_image(buf.getvalue(), HW, 10_000, "f", out)
    assert into is out and np.array_equal(out, alone)
