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
from pathlib import Path

import msgpack
import numpy as np
import pytest
from PIL import Image

from service import body as body_module
from service.errors import ServiceError
from service.schemas import PlanFrame, PlanRequest, StreamFrame
from service.validation import InputSpec, PrepareOptions, fast_frame_digest, frame_digest, plausible_cameras, prepare_frame, stacked_calibration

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
    reference = {"vectorised_checks": False, "fast_digest": False, "inline_decode_max_pixels": 0,
                 "inline_parse_max_bytes_msgpack": 256 * 1024}
    apps = {"shipped": client_factory(SHIPPED), "reference": client_factory(SHIPPED, **reference)}
    requests = _world_requests(3, "same")
    bad = copy.deepcopy(requests[0])
    bad["frames"][0]["cameras"]["CAM_BACK"]["image"] = b"\xff\xd8\xff not a jpeg"
    bad["frames"][0]["session_id"] = "bad"
    replies: dict[str, list] = {name: [] for name in apps}
    headers = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
    for name, client in apps.items():
        for req in [*requests, requests[-1]]:  # the last one re-sent: a replay
            r = client.post("/v1/plan", content=msgpack.packb(req, use_bin_type=True), headers=headers)
            assert r.status_code == 200, r.text
            replies[name].append(_without_timing(msgpack.unpackb(r.content)))
        r = client.post("/v1/plan", content=msgpack.packb(bad, use_bin_type=True), headers=headers)
        replies[name].append((r.status_code, r.json()))
    assert replies["shipped"][-2]["results"][0]["replay"] is True
    assert replies["shipped"][-1][0] == 422 and replies["shipped"][-1][1]["error"]["field"] == "frames[0].cameras.CAM_BACK.image"
    assert replies["shipped"] == replies["reference"]
