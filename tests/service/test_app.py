"""The HTTP API on a real tiny export (TestClient): contract, bad input, sessions, batching, overload."""

from __future__ import annotations

import base64
import copy
import json
import threading
import time

import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.engine import Engine
from tests.conftest import pose
from tests.service.conftest import FakeClock, drive, frame_json, make_settings, metric, png_bytes, twelve_hz, wait_ready

# --------------------------------------------------------------------------- bad input leaves no trace

LIMITS = dict(max_body_bytes=4_000_000, max_pixels=50_000, max_frames_per_request=4, max_batch_size=2)


@pytest.fixture(scope="module")
def strict(warp_model):
    """A client with small limits and a session 's' holding two frames (t = 1.0, 1.5)."""
    client = TestClient(create_app(make_settings(warp_model.model_dir, **LIMITS)))
    with client:
        wait_ready(client)
        frames = drive(warp_model.cfg, [1.0, 1.5, 2.0, 2.5], seed=7)
        for f in frames[:2]:
            r = client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="s")]})
            assert r.status_code == 200, r.text
        yield client, frames


def good(strict_fixture, warp_model, i: int = 2, session_id: str = "s") -> dict:
    _, frames = strict_fixture
    return frame_json(frames[i], warp_model.cameras, session_id=session_id)


def set_path(body: dict, path: list, value=None, delete: bool = False) -> dict:
    node = body
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return body


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def scaled_pose(scale: float) -> list:
    p = np.eye(4)
    p[0, 0] = scale
    return p.tolist()


CAM = ["cameras", "CAM_FRONT"]


def case_bodies(frame: dict, other: dict, cameras: list[str]) -> dict[str, tuple]:
    """name -> (body or (raw bytes, content type), status, code, field)."""
    f = lambda: copy.deepcopy(frame)  # noqa: E731
    wrap = lambda *frames: {"frames": list(frames)}  # noqa: E731
    odd_png = b64(png_bytes(np.zeros((95, 256, 3), np.uint8)))
    big_png = b64(png_bytes(np.zeros((200, 300, 3), np.uint8)))
    inf_pose = json.dumps(wrap(set_path(f(), ["ego_to_global", 0, 3], "INF"))).replace('"INF"', "1e999")
    nan_mp = f()
    nan_mp["ego_to_global"][0][3] = float("nan")
    raw_short = frame_msgpack_from(frame)
    later = f()
    later["timestamp"] = frame["timestamp"] + 0.5
    mp = frame_msgpack_from(frame, short=False)
    mp_bin_time = {**copy.deepcopy(mp), "timestamp": b"\x00" * 8}
    mp_str_image = copy.deepcopy(mp)
    mp_str_image["cameras"]["CAM_FRONT"]["image"] = b64(mp["cameras"]["CAM_FRONT"]["image"])
    huge_png = bytearray(png_bytes(np.zeros((96, 256, 3), np.uint8)))
    huge_png[16:24] = (50_000).to_bytes(4, "big") + (50_000).to_bytes(4, "big")  # the header claims 2.5e9 pixels
    return {
        "bad_json": ((b'{"frames": [', "application/json"), 400, "bad_json", None),
        "bad_msgpack": ((b"\xc1\xc1", "application/msgpack"), 400, "bad_msgpack", None),
        "not_an_object": ((b"[1, 2]", "application/json"), 422, "invalid_field", None),
        "media_type": ((b"a,b", "text/csv"), 415, "unsupported_media_type", "content-type"),
        "text_plain": ((json.dumps(wrap(f())).encode(), "text/plain"), 415, "unsupported_media_type", "content-type"),
        "no_content_type": ((json.dumps(wrap(f())).encode(), None), 415, "unsupported_media_type", "content-type"),
        "timestamp_as_string": (wrap(set_path(f(), ["timestamp"], "3.0")), 422, "bad_timestamp", "frames[0].timestamp"),
        "timestamp_as_bool": (wrap(set_path(f(), ["timestamp"], True)), 422, "bad_timestamp", "frames[0].timestamp"),
        "reset_as_string": (wrap(set_path(f(), ["reset"], "yes")), 422, "invalid_field", "frames[0].reset"),
        "msgpack_timestamp_as_bin": ((msgpack.packb(wrap(mp_bin_time)), "application/msgpack"), 422, "bad_timestamp", "frames[0].timestamp"),
        "msgpack_image_as_str": ((msgpack.packb(wrap(mp_str_image)), "application/x-msgpack"), 422, "bad_image", "frames[0].cameras.CAM_FRONT.image"),
        "png_header_too_many_pixels": (wrap(set_path(f(), CAM + ["image"], b64(bytes(huge_png)))), 413, "too_many_pixels", "frames[0].cameras.CAM_FRONT.image"),
        "ten_thousand_frames": (wrap(*[{}] * 10_000), 413, "too_many_frames", "frames"),
        "huge_focal": (wrap(set_path(f(), CAM + ["intrinsics", 0, 0], 1e300)), 422, "bad_intrinsics", "frames[0].cameras.CAM_FRONT.intrinsics"),
        "huge_principal_point": (wrap(set_path(f(), CAM + ["intrinsics", 0, 2], 1e300)), 422, "bad_intrinsics", "frames[0].cameras.CAM_FRONT.intrinsics"),
        "huge_post_rot": (wrap(set_path(f(), CAM + ["post_rot", 0, 0], 1e300)), 422, "bad_augmentation", "frames[0].cameras.CAM_FRONT.post_rot"),
        "huge_post_tran": (wrap(set_path(f(), CAM + ["post_tran", 0], 1e300)), 422, "bad_augmentation", "frames[0].cameras.CAM_FRONT.post_tran"),
        "huge_camera_offset": (wrap(set_path(f(), CAM + ["cam_to_ego", 0, 3], 1e300)), 422, "bad_pose", "frames[0].cameras.CAM_FRONT.cam_to_ego"),
        "huge_ego_status": (wrap(set_path(f(), ["ego_status"], [1e300] * 9)), 422, "bad_ego_status", "frames[0].ego_status"),
        "dot_session_id": (wrap(set_path(f(), ["session_id"], "..")), 422, "bad_session_id", "frames[0].session_id"),
        "missing_camera": (wrap(set_path(f(), ["cameras", cameras[-1]], delete=True)), 422, "missing_camera", f"frames[0].cameras.{cameras[-1]}"),
        "extra_camera": (wrap(set_path(f(), ["cameras", "CAM_ROOF"], frame["cameras"]["CAM_FRONT"])), 422, "unknown_camera", "frames[0].cameras.CAM_ROOF"),
        "wrong_image_size": (wrap(set_path(f(), CAM + ["image"], odd_png)), 422, "wrong_image_size", "frames[0].cameras.CAM_FRONT.image"),
        "undecodable_image": (wrap(set_path(f(), CAM + ["image"], b64(b"\x89PNG\r\n\x1a\nbroken"))), 422, "bad_image", "frames[0].cameras.CAM_FRONT.image"),
        "bad_base64": (wrap(set_path(f(), CAM + ["image"], "%%%")), 422, "bad_image", "frames[0].cameras.CAM_FRONT.image"),
        "too_many_pixels": (wrap(set_path(f(), CAM + ["image"], big_png)), 413, "too_many_pixels", "frames[0].cameras.CAM_FRONT.image"),
        "non_finite_pose": ((inf_pose.encode(), "application/json"), 422, "bad_pose", "frames[0].ego_to_global[0][3]"),
        "non_finite_pose_msgpack": ((msgpack.packb(wrap(nan_mp)), "application/msgpack"), 422, "bad_pose", "frames[0].ego_to_global[0][3]"),
        "non_rigid_pose": (wrap(set_path(f(), ["ego_to_global"], scaled_pose(1.2))), 422, "bad_pose", "frames[0].ego_to_global"),
        "non_rigid_cam_to_ego": (wrap(set_path(f(), CAM + ["cam_to_ego"], scaled_pose(0.5))), 422, "bad_pose", "frames[0].cameras.CAM_FRONT.cam_to_ego"),
        "negative_focal": (wrap(set_path(f(), CAM + ["intrinsics", 0, 0], -500.0)), 422, "bad_intrinsics", "frames[0].cameras.CAM_FRONT.intrinsics"),
        "skewed_intrinsics": (wrap(set_path(f(), CAM + ["intrinsics", 2, 0], 0.5)), 422, "bad_intrinsics", "frames[0].cameras.CAM_FRONT.intrinsics"),
        "intrinsics_shape": (wrap(set_path(f(), CAM + ["intrinsics"], [[1.0, 0.0, 1.0]])), 422, "bad_intrinsics", "frames[0].cameras.CAM_FRONT.intrinsics"),
        "unknown_command": (wrap(set_path(f(), ["command"], "reverse")), 422, "unknown_command", "frames[0].command"),
        "command_out_of_range": (wrap(set_path(f(), ["command"], 3)), 422, "unknown_command", "frames[0].command"),
        "bad_session_id": (wrap(set_path(f(), ["session_id"], "car 1/../x")), 422, "bad_session_id", "frames[0].session_id"),
        "unknown_field": (wrap(set_path(f(), ["speed"], 3.0)), 422, "unknown_field", "frames[0].speed"),
        "missing_timestamp": (wrap(set_path(f(), ["timestamp"], delete=True)), 422, "missing_field", "frames[0].timestamp"),
        "ego_status_length": (wrap(set_path(f(), ["ego_status"], [0.0] * 8)), 422, "bad_ego_status", "frames[0].ego_status"),
        "raw_pixels_short": ((msgpack.packb(wrap(raw_short)), "application/msgpack"), 422, "bad_image", "frames[0].cameras.CAM_FRONT.pixels.data"),
        "oversized_body": ((b" " * 4_000_001, "application/json"), 413, "payload_too_large", None),
        "too_many_frames": (wrap(*[f() for _ in range(5)]), 413, "too_many_frames", "frames"),
        "second_frame_bad": (wrap(f(), set_path(copy.deepcopy(later), ["cameras", cameras[0]], delete=True)), 422, "missing_camera", f"frames[1].cameras.{cameras[0]}"),
        "other_session_bad": (wrap(other, set_path(f(), CAM + ["image"], odd_png)), 422, "wrong_image_size", "frames[1].cameras.CAM_FRONT.image"),
        "out_of_order": (wrap(set_path(f(), ["timestamp"], 1.2)), 409, "out_of_order", "frames[0].timestamp"),
        "duplicate_timestamp": (wrap(set_path(f(), ["timestamp"], 1.5)), 409, "duplicate_timestamp", "frames[0].timestamp"),
        "duplicate_in_request": (wrap(f(), f()), 409, "duplicate_timestamp", "frames[1].timestamp"),
        "order_with_new_session": (wrap(other, set_path(f(), ["timestamp"], 1.0)), 409, "out_of_order", "frames[1].timestamp"),
    }


def frame_msgpack_from(frame: dict, short: bool = True) -> dict:
    """The frame for msgpack (images as bin); with ``short``, CAM_FRONT as raw pixels one byte short."""
    out = copy.deepcopy(frame)
    for cam in out["cameras"].values():
        cam["image"] = base64.b64decode(cam["image"])
    if not short:
        return out
    cam = out["cameras"]["CAM_FRONT"]
    del cam["image"]
    cam["pixels"] = {"shape": [96, 256, 3], "data": bytes(96 * 256 * 3 - 1)}
    return out


CASES = [
    "bad_json", "bad_msgpack", "not_an_object", "media_type", "missing_camera", "extra_camera", "wrong_image_size",
    "undecodable_image", "bad_base64", "too_many_pixels", "non_finite_pose", "non_finite_pose_msgpack", "non_rigid_pose",
    "non_rigid_cam_to_ego", "negative_focal", "skewed_intrinsics", "intrinsics_shape", "unknown_command",
    "command_out_of_range", "bad_session_id", "unknown_field", "missing_timestamp", "ego_status_length",
    "raw_pixels_short", "oversized_body", "too_many_frames", "second_frame_bad", "other_session_bad", "out_of_order",
    "duplicate_timestamp", "duplicate_in_request", "order_with_new_session",
    "text_plain", "no_content_type", "timestamp_as_string", "timestamp_as_bool", "reset_as_string",
    "msgpack_timestamp_as_bin", "msgpack_image_as_str", "png_header_too_many_pixels", "ten_thousand_frames",
    "huge_focal", "huge_principal_point", "huge_post_rot", "huge_post_tran", "huge_camera_offset", "huge_ego_status",
    "dot_session_id",
]  # fmt: skip


def state(client: TestClient) -> tuple:
    store = client.app.state.service.store
    return client.get("/v1/sessions/s?digest=true").json()["digest"], store.ids()


@pytest.mark.parametrize("case", CASES)
def test_bad_input_gets_4xx_and_changes_nothing(strict, warp_model, case):
    client, frames = strict
    other = frame_json(frames[0], warp_model.cameras, session_id="brand-new")
    body, status, code, field = case_bodies(good(strict, warp_model), other, warp_model.cameras)[case]
    before = state(client)
    if isinstance(body, tuple):
        r = client.post("/v1/plan", content=body[0], headers={"Content-Type": body[1]} if body[1] else {})
    else:
        r = client.post("/v1/plan", json=body)
    assert r.status_code == status, r.text
    assert set(r.json()) == {"error"}
    assert r.json()["error"]["code"] == code
    assert r.json()["error"]["field"] == field
    assert "Traceback" not in r.text
    assert r.headers["x-request-id"]
    assert state(client) == before
    # and the server is fine: the good frame still goes through afterwards (then is undone by a fresh session)


def test_server_still_plans_after_bad_input(strict, warp_model):
    client, _ = strict
    body = {"frames": [good(strict, warp_model, session_id="after-bad")]}
    assert client.post("/v1/plan", json=body).status_code == 200


def test_path_errors(strict):
    client, _ = strict
    r = client.get("/v1/sessions/bad%20id")
    assert (r.status_code, r.json()["error"]["code"], r.json()["error"]["field"]) == (422, "bad_session_id", "session_id")
    r = client.get("/v1/sessions/nobody")
    assert (r.status_code, r.json()["error"]["code"]) == (404, "session_not_found")
    r = client.get("/v2/nothing")
    assert (r.status_code, r.json()["error"]["code"]) == (404, "not_found")
    r = client.get("/v1/plan")
    assert (r.status_code, r.json()["error"]["code"]) == (405, "method_not_allowed")
    r = client.get("/v1/sessions/s", params={"digest": "maybe"})
    assert (r.status_code, r.json()["error"]["field"]) == (422, "digest")
    for dots in ("%2E", "%2E%2E"):  # "." and ".." are path segments, never session ids
        r = client.get(f"/v1/sessions/{dots}")
        assert (r.status_code, r.json()["error"]["code"]) == (422, "bad_session_id"), r.text


def test_allow_lists_every_method_of_a_path(strict):
    client, _ = strict
    r = client.options("/v1/sessions/s")
    assert r.status_code == 204 and r.headers["allow"] == "DELETE, GET, OPTIONS"  # OPTIONS last
    r = client.post("/v1/sessions/s")
    assert r.status_code == 405 and r.headers["allow"] == "DELETE, GET"
    assert r.json()["error"]["code"] == "method_not_allowed"
    assert client.options("/v1/plan").headers["allow"] == "POST, OPTIONS"


def test_openapi_path_parameter_carries_the_session_pattern(strict):
    from service.schemas import SESSION_ID_PATTERN

    client, _ = strict
    spec = client.get("/openapi.json").json()
    for method in ("get", "delete"):
        (param,) = [p for p in spec["paths"]["/v1/sessions/{session_id}"][method]["parameters"] if p["name"] == "session_id"]
        assert param["schema"]["pattern"] == SESSION_ID_PATTERN and param["schema"]["maxLength"] == 128
    assert spec["components"]["schemas"]["PlanRequest"]["properties"]["frames"]["maxItems"] == LIMITS["max_frames_per_request"]
    assert "application/x-msgpack" in spec["paths"]["/v1/plan"]["post"]["requestBody"]["content"]


def test_failures_are_counted_by_reason(strict):
    client, _ = strict
    text = client.get("/metrics").text
    assert 'resworld_failures_total{reason="wrong_image_size"}' in text
    assert 'resworld_requests_total{endpoint="plan",status="422"}' in text


# --------------------------------------------------------------------------- contract


def test_health_model_docs_request_id(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2)
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json()["ready"] is True
    info = client.get("/v1/model").json()
    assert info["hash"] == warp_model.manifest.model_hash
    assert info["trained"] is False and info["weights_source"] == "random-init seed 0"
    assert info["temporal_mode"] == "warp" and info["cameras"] == warp_model.cameras
    assert info["waypoint_times_s"] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    spec = client.get("/openapi.json").json()
    assert {"/v1/plan", "/plan", "/v1/sessions/{session_id}", "/v1/model", "/readyz"} <= set(spec["paths"])
    assert {"PlanRequest", "CameraInput", "FrameResult", "ErrorResponse"} <= set(spec["components"]["schemas"])
    assert client.get("/docs").status_code == 200
    r = client.get("/healthz", headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    assert len(client.get("/nope").headers["x-request-id"]) == 32


def test_plan_alias_reply_and_timing(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2)
    f = drive(warp_model.cfg, [0.0], seed=3)[0]
    r = client.post("/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="alias")]})
    assert r.status_code == 200, r.text
    res = r.json()["results"][0]
    assert res["modes"] is None
    assert np.array(res["final_waypoints"]).shape == (6, 2)
    assert res["model"] == {"name": "resworld-tiny", "version": warp_model.manifest.model_version, "hash": warp_model.manifest.model_hash}
    assert res["history"] == {
        "frames": [
            {"slot": 0, "target_timestamp": 0.0, "timestamp": 0.0, "stand_in": False, "thinned": False},
            {"slot": 1, "target_timestamp": -0.5, "timestamp": 0.0, "stand_in": True, "thinned": False},
            {"slot": 2, "target_timestamp": -1.0, "timestamp": 0.0, "stand_in": True, "thinned": False},
        ],
        "reset": True,
        "reset_reason": "session_start",
        "history_length": 1,
        "source": "none",
        "store": "local",
    }
    timing = res["timing"]
    assert set(timing) == {"decode_ms", "queue_ms", "image_ms", "bev_ms", "head_ms", "total_ms", "batch_size"}
    assert timing["total_ms"] >= timing["image_ms"] + timing["bev_ms"] + timing["head_ms"] > 0


def test_ordering_reset_gap_jump(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2)
    frames = drive(warp_model.cfg, [0.0, 0.5, 5.0, 5.5], seed=4)
    post = lambda f, **kw: client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="o", **kw)]})  # noqa: E731
    assert post(frames[0]).status_code == 200
    first = post(frames[1]).json()["results"][0]
    assert first["history"]["reset"] is False
    resent = post(frames[1])  # the same frame again (a lost reply): answered as a replay
    assert resent.status_code == 200 and resent.json()["results"][0] == {**first, "replay": True}
    other = copy.deepcopy(frames[1])
    other.command = (other.command + 1) % 3  # other content at the committed timestamp: refused
    assert post(other).status_code == 409
    # a client reset restarts the clock: an earlier time is fine
    res = post(frames[0], reset=True).json()["results"][0]
    assert res["history"]["reset_reason"] == "client_reset" and res["history"]["history_length"] == 1
    assert post(frames[1]).status_code == 200
    res = post(frames[2]).json()["results"][0]  # 4.5 s later
    assert res["history"]["reset_reason"] == "gap"
    jumped = copy.deepcopy(frames[3])
    jumped.pose = frames[3].pose @ pose(300.0, 0.0, 0.0)
    res = post(jumped).json()["results"][0]
    assert res["history"]["reset_reason"] == "pose_jump"
    info = client.get("/v1/sessions/o").json()
    assert info["frames_seen"] == 6 and info["resets"] == 4 and info["history_length"] == 1  # the replay counts nothing
    assert metric(client, "resworld_history_resets_total", reason="pose_jump") == 1


def test_memory_is_bounded_and_reported(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2)
    times = twelve_hz(20, seed=5)
    frames = drive(warp_model.cfg, times, seed=5)
    for f in frames:
        assert client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="mem")]}).status_code == 200
    info = client.get("/v1/sessions/mem").json()
    horizon = 2 * 0.5 + 0.15
    assert info["history_length"] == sum(1 for t in times if t >= times[-1] - horizon - 1e-9)
    bev = 64 * 32 * 32 * 4
    assert bev * info["history_length"] <= info["cached_bytes"] <= (bev + 1024) * info["history_length"]
    assert metric(client, "resworld_cached_bytes") == info["cached_bytes"]


def test_delete_session(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2)
    f = drive(warp_model.cfg, [0.0], seed=6)[0]
    client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="d")]})
    r = client.delete("/v1/sessions/d")
    assert r.status_code == 200 and r.json()["deleted"] and r.json()["freed_bytes"] > 0
    assert client.get("/v1/sessions/d").status_code == 404
    assert client.delete("/v1/sessions/d").status_code == 404


def test_ttl_eviction(warp_model, client_factory):
    clock = FakeClock()
    client = client_factory(warp_model.model_dir, max_batch_size=2, session_ttl_s=300, clock=clock)
    f = drive(warp_model.cfg, [0.0], seed=6)[0]
    assert client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="ttl")]}).status_code == 200
    clock.now += 299
    assert client.get("/v1/sessions/ttl").json()["expires_in_s"] == pytest.approx(1.0)
    clock.now += 2
    assert client.get("/v1/sessions/ttl").status_code == 404
    assert metric(client, "resworld_session_evictions_total", reason="ttl") == 1
    assert metric(client, "resworld_active_sessions") == 0


def test_session_cap(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2, max_sessions=2, retry_after_s=7)
    f = drive(warp_model.cfg, [0.0], seed=6)[0]
    post = lambda sid: client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id=sid)]})  # noqa: E731
    assert post("a").status_code == 200 and post("b").status_code == 200
    r = post("c")
    assert (r.status_code, r.json()["error"]["code"]) == (503, "too_many_sessions")
    assert r.headers["retry-after"] == "7"
    assert client.get("/v1/sessions/c").status_code == 404
    client.delete("/v1/sessions/a")
    assert post("c").status_code == 200


def test_api_key(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2, api_key="s3cret")
    r = client.get("/v1/model")
    assert (r.status_code, r.json()["error"]["code"]) == (401, "unauthorized")
    assert r.headers["www-authenticate"] == "Bearer"
    assert client.get("/v1/model", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.get("/v1/model", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert client.post("/plan", json={}).status_code == 401
    assert client.get("/healthz").status_code == 200 and client.get("/readyz").status_code == 200


# --------------------------------------------------------------------------- batching and overload


def test_two_sessions_share_a_batch_and_answer_as_alone(any_model, client_factory):
    """Both temporal modes: in project mode the bev stage runs B x T frames in one call.

    The batch is full at two frames, so it runs the moment the second arrives; the long delay
    only keeps a starved event loop on a loaded machine from splitting it. Alone = batches of one.
    """
    client = client_factory(any_model.model_dir, max_batch_size=2, max_queue_delay_ms=5000.0)
    alone = client_factory(any_model.model_dir, max_batch_size=1)
    fa, fb = drive(any_model.cfg, [0.0, 0.5], seed=8), drive(any_model.cfg, [0.0, 0.5], seed=9)
    cams = any_model.cameras
    together = []
    for i in range(2):
        r = client.post("/v1/plan", json={"frames": [frame_json(fa[i], cams, session_id="A"), frame_json(fb[i], cams, session_id="B")]})
        assert r.status_code == 200, r.text
        together.append(r.json()["results"])
        assert [res["timing"]["batch_size"] for res in together[-1]] == [2, 2]
    for sid, frames, col in (("A2", fa, 0), ("B2", fb, 1)):
        for i in range(2):
            res = alone.post("/v1/plan", json={"frames": [frame_json(frames[i], cams, session_id=sid)]}).json()["results"][0]
            assert res["timing"]["batch_size"] == 1
            np.testing.assert_allclose(res["final_waypoints"], together[i][col]["final_waypoints"], atol=1e-5)
            np.testing.assert_allclose(res["prior_waypoints"], together[i][col]["prior_waypoints"], atol=1e-5)


def test_concurrent_requests_are_batched(warp_model, client_factory, monkeypatch):
    """While the engine is busy, later requests queue and then run as one batch (no timing window)."""
    client = client_factory(warp_model.model_dir, max_batch_size=4, max_queue_delay_ms=0.0)
    engine = client.app.state.service.engine
    original, busy, release = engine.run_batch, threading.Event(), threading.Event()

    def held_first(jobs):
        if not busy.is_set():
            busy.set()
            assert release.wait(30), "the test never released the engine"
        return original(jobs)

    monkeypatch.setattr(engine, "run_batch", held_first)
    frames = drive(warp_model.cfg, [0.0, 0.5, 1.0], seed=10)
    bodies = [{"frames": [frame_json(f, warp_model.cameras, session_id=f"c{i}")]} for i, f in enumerate(frames)]
    results: list = [None] * 3

    def post(i):
        results[i] = client.post("/v1/plan", json=bodies[i])

    threads = [threading.Thread(target=post, args=(i,)) for i in range(3)]
    threads[0].start()
    assert busy.wait(30)
    for t in threads[1:]:
        t.start()
    deadline = time.monotonic() + 30
    while engine.queue_depth < 2 and time.monotonic() < deadline:  # both queued behind the held batch
        time.sleep(0.005)
    release.set()
    for t in threads:
        t.join()
    sizes = [r.json()["results"][0]["timing"]["batch_size"] for r in results]
    assert sizes == [1, 2, 2], sizes
    assert "resworld_batch_size_bucket" in client.get("/metrics").text


def test_full_queue_gets_503_and_changes_nothing(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=1, max_queue_size=1, max_queue_delay_ms=0.0, retry_after_s=2)
    frames = drive(warp_model.cfg, [0.0] * 4, seed=11)
    body = {"frames": [frame_json(f, warp_model.cameras, session_id=f"q{i}") for i, f in enumerate(frames)]}
    r = client.post("/v1/plan", json=body)
    assert (r.status_code, r.json()["error"]["code"]) == (503, "queue_full")
    assert r.headers["retry-after"] == "2"
    assert len(client.app.state.service.store) == 0
    assert metric(client, "resworld_failures_total", reason="queue_full") == 1


def test_readiness_waits_for_warm_up(warp_model, client_factory, monkeypatch):
    gate = threading.Event()
    original = Engine.warm_up

    def slow_warm_up(self, batch_sizes=(1,)):
        assert gate.wait(30), "test never opened the gate"
        original(self, batch_sizes)

    monkeypatch.setattr(Engine, "warm_up", slow_warm_up)
    client = client_factory(warp_model.model_dir, ready=False, max_batch_size=2)
    deadline = time.monotonic() + 30
    while client.get("/readyz").json()["status"] != "warming_up" and time.monotonic() < deadline:
        time.sleep(0.02)
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json() == {"ready": False, "status": "warming_up", "detail": None}
    assert client.get("/healthz").status_code == 200
    assert client.get("/v1/model").status_code == 200
    f = drive(warp_model.cfg, [0.0], seed=12)[0]
    r = client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="early")]})
    assert (r.status_code, r.json()["error"]["code"]) == (503, "not_ready")
    assert metric(client, "resworld_ready") == 0
    gate.set()
    wait_ready(client)
    assert client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="early")]}).status_code == 200
    assert metric(client, "resworld_ready") == 1


def test_inference_failure_is_a_500_envelope(warp_model, client_factory, monkeypatch):
    client = client_factory(warp_model.model_dir, max_batch_size=2)
    frames = drive(warp_model.cfg, [0.0, 0.5], seed=13)
    client.post("/v1/plan", json={"frames": [frame_json(frames[0], warp_model.cameras, session_id="x")]})
    before = client.get("/v1/sessions/x?digest=true").json()["digest"]
    engine = client.app.state.service.engine

    def broken(jobs):
        raise RuntimeError("onnxruntime exploded")

    monkeypatch.setattr(engine, "run_batch", broken)
    r = client.post("/v1/plan", json={"frames": [frame_json(frames[1], warp_model.cameras, session_id="x")]})
    assert (r.status_code, r.json()["error"]["code"]) == (500, "internal")
    assert "exploded" not in r.text and "Traceback" not in r.text
    assert client.get("/v1/sessions/x?digest=true").json()["digest"] == before


def test_metrics_are_per_app(warp_model, client_factory):
    a = client_factory(warp_model.model_dir, max_batch_size=2)
    b = client_factory(warp_model.model_dir, max_batch_size=2)
    a.get("/healthz")
    a.get("/healthz")
    assert metric(a, "resworld_requests_total", endpoint="healthz", status="200") == 2
    assert 'endpoint="healthz"' not in b.get("/metrics").text
    for name in ("resworld_queue_seconds", "resworld_stage_seconds", "resworld_request_latency_seconds", "resworld_batch_size",
                 "resworld_active_sessions", "resworld_cached_bytes", "resworld_session_evictions_total", "resworld_failures_total"):
        assert name in a.get("/metrics").text


@pytest.mark.parametrize("allow_spinning", [False, True])
def test_runtime_settings_reach_every_onnxruntime_session(warp_model, client_factory, allow_spinning):
    client = client_factory(warp_model.model_dir, allow_spinning=allow_spinning, intra_op_threads=1)
    sessions = client.app.state.service.engine.runtime.sessions
    assert set(sessions) == {"image_stage", "bev_stage", "head"}
    for session in sessions.values():
        so = session.get_session_options()
        assert so.intra_op_num_threads == 1
        assert so.get_session_config_entry("session.intra_op.allow_spinning") == ("1" if allow_spinning else "0")


@pytest.mark.parametrize("setting", [None, True, False])
def test_cpu_arena_defaults_by_model_size_and_the_setting_wins(warp_model, client_factory, setting):
    """Unset: on for tiny-size inputs, off from the official 256 x 704 up; an explicit setting wins."""
    from dataclasses import replace

    from service.loading import cpu_mem_arena

    client = client_factory(warp_model.model_dir, enable_cpu_mem_arena=setting)
    service = client.app.state.service
    assert cpu_mem_arena(service.settings, service.manifest) is (True if setting is None else setting)
    for session in service.engine.runtime.sessions.values():
        assert session.get_session_options().enable_cpu_mem_arena is (True if setting is None else setting)
    official_size = replace(warp_model.manifest, image_height=256, image_width=704)
    assert cpu_mem_arena(service.settings, official_size) is (False if setting is None else setting)


# --------------------------------------------------------------------------- bounds and finiteness


@pytest.mark.parametrize("output", ["final_trajectory", "cached features"])
def test_non_finite_output_is_an_error_and_commits_nothing(warp_model, client_factory, monkeypatch, output):
    """The range checks make this unreachable with real inputs; the fake reaches the state they guard."""
    client = client_factory(warp_model.model_dir, max_batch_size=2)
    frames = drive(warp_model.cfg, [0.0, 0.5, 1.0], seed=14)
    post = lambda f: client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="nf")]})  # noqa: E731
    assert post(frames[0]).status_code == 200
    before = client.get("/v1/sessions/nf?digest=true").json()["digest"]
    engine = client.app.state.service.engine
    original = engine.run_batch

    def poisoned(jobs):
        outs = original(jobs)
        for out in outs:
            if output == "final_trajectory":
                out.final_trajectory[0, 0, 0] = np.nan
            else:
                out.cached.features.flat[0] = np.inf
        return outs

    monkeypatch.setattr(engine, "run_batch", poisoned)
    r = post(frames[1])
    assert (r.status_code, r.json()["error"]["code"], r.json()["error"]["field"]) == (422, "non_finite_output", "frames[0]")
    assert output in r.json()["error"]["message"]
    assert client.get("/v1/sessions/nf?digest=true").json()["digest"] == before
    monkeypatch.setattr(engine, "run_batch", original)
    for f in frames[1:]:  # the next valid frames plan normally: nothing non-finite entered the history
        res = post(f).json()["results"][0]
        assert np.isfinite(res["final_waypoints"]).all() and np.isfinite(res["prior_waypoints"]).all()


def test_byte_budget_evicts_idle_sessions_and_says_so(warp_model, client_factory):
    clock = FakeClock()
    bev = 64 * 32 * 32 * 4
    client = client_factory(warp_model.model_dir, max_batch_size=2, max_cached_bytes=2 * bev + 4096, clock=clock)
    frames = drive(warp_model.cfg, [0.0, 0.5], seed=15)
    post = lambda f, sid: client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id=sid)]})  # noqa: E731
    assert post(frames[0], "old").status_code == 200
    clock.now += 1
    assert post(frames[0], "new").status_code == 200
    clock.now += 1
    assert post(frames[1], "new").status_code == 200  # a third frame does not fit: "old" is idle and least recent
    assert client.get("/v1/sessions/old").status_code == 404
    assert metric(client, "resworld_session_evictions_total", reason="budget") == 1
    assert metric(client, "resworld_cached_bytes") <= metric(client, "resworld_cached_bytes_budget") == 2 * bev + 4096
    res = post(frames[1], "old").json()["results"][0]
    assert res["history"]["reset_reason"] == "evicted" and all(s["stand_in"] for s in res["history"]["frames"][1:])


def test_frame_cap_thins_history_and_says_so(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2, max_frames_per_session=4)
    times = [round(0.05 * i, 6) for i in range(11)] + [1.03]  # 20 Hz, then t=1.03 wants t=0.53 and t=0.03
    frames = drive(warp_model.cfg, times, seed=16)
    for f in frames[:-1]:
        assert client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="cap")]}).status_code == 200
    assert client.get("/v1/sessions/cap").json()["history_length"] == 4
    res = client.post("/v1/plan", json={"frames": [frame_json(frames[-1], warp_model.cameras, session_id="cap")]}).json()
    slots = res["results"][0]["history"]["frames"]
    assert slots[1]["timestamp"] == 0.5 and not slots[1]["thinned"]  # past the newest cached frame: nothing dropped
    assert slots[2]["timestamp"] == 0.0 and slots[2]["thinned"] is True  # 0.05 was nearer, and the cap dropped it


def test_replay_survives_the_request_encoding(warp_model, client_factory):
    """A frame re-sent as msgpack after a JSON first send is still the same content."""
    from tests.service.conftest import frame_msgpack

    client = client_factory(warp_model.model_dir, max_batch_size=2)
    f = drive(warp_model.cfg, [0.0], seed=17)[0]
    first = client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="rp")], "all_modes": True})
    body = msgpack.packb({"frames": [frame_msgpack(f, warp_model.cameras, session_id="rp")]})
    again = client.post("/v1/plan", content=body, headers={"Content-Type": "application/msgpack", "Accept": "application/json"})
    assert again.status_code == 200, again.text
    one, two = first.json()["results"][0], again.json()["results"][0]
    assert two["replay"] is True and one["replay"] is False
    assert two["final_waypoints"] == one["final_waypoints"] and two["timing"] == one["timing"]
    assert two["modes"] is None and one["modes"] is not None  # all_modes belongs to the request, not the frame
    assert metric(client, "resworld_replays_total") == 1 and metric(client, "resworld_frames_total") == 1


# --------------------------------------------------------------------------- every wait answers 504 with its code


@pytest.fixture
def deadline_client(warp_model, client_factory):
    """A ready client; each test below gives a request 0.3 s (``_short_deadline``) and holds one wait past it.

    Decoding goes to the decode pool (``inline_decode_max_pixels=0``): that is the wait the
    decode-deadline test holds; a request decoded inline on the event loop has none."""
    return client_factory(warp_model.model_dir, max_batch_size=2, inline_decode_max_pixels=0)


def _short_deadline(client, monkeypatch) -> None:
    service = client.app.state.service
    monkeypatch.setattr(service, "deadline_for", lambda arrival: arrival + 0.3)


def _post(client, warp_model, frame, session_id: str):
    return client.post("/v1/plan", json={"frames": [frame_json(frame, warp_model.cameras, session_id=session_id)]})


def test_a_decode_past_the_deadline_is_504_decode_timeout(deadline_client, warp_model, monkeypatch):
    service = deadline_client.app.state.service
    release = threading.Event()
    original = service._prepare_all

    def stalled(frames):
        assert release.wait(30), "the test never released the decoder"
        return original(frames)

    monkeypatch.setattr(service, "_prepare_all", stalled)
    _short_deadline(deadline_client, monkeypatch)
    f = drive(warp_model.cfg, [0.0], seed=40)[0]
    try:
        r = _post(deadline_client, warp_model, f, "slow-decode")
    finally:
        release.set()
    assert (r.status_code, r.json()["error"]["code"]) == (504, "decode_timeout"), r.text
    assert deadline_client.get("/v1/sessions/slow-decode").status_code == 404
    assert metric(deadline_client, "resworld_failures_total", reason="decode_timeout") == 1


def test_a_session_lock_held_past_the_deadline_is_504_session_busy(deadline_client, warp_model, monkeypatch):
    frames = drive(warp_model.cfg, [0.0, 0.5], seed=41)
    assert _post(deadline_client, warp_model, frames[0], "held").status_code == 200
    before = deadline_client.get("/v1/sessions/held?digest=true").json()["digest"]
    lock = deadline_client.app.state.service.store.get("held").lock
    deadline_client.portal.call(lock.acquire)  # what another request of the session would hold
    try:
        with monkeypatch.context() as short:
            _short_deadline(deadline_client, short)
            r = _post(deadline_client, warp_model, frames[1], "held")
    finally:
        deadline_client.portal.call(lock.release)
    assert (r.status_code, r.json()["error"]["code"]) == (504, "session_busy"), r.text
    assert deadline_client.get("/v1/sessions/held?digest=true").json()["digest"] == before
    assert _post(deadline_client, warp_model, frames[1], "held").status_code == 200


def test_an_engine_past_the_deadline_is_504_timeout(deadline_client, warp_model, monkeypatch):
    engine = deadline_client.app.state.service.engine
    release, original = threading.Event(), engine.run_batch

    def stalled(jobs):
        assert release.wait(30), "the test never released the engine"
        return original(jobs)

    monkeypatch.setattr(engine, "run_batch", stalled)
    _short_deadline(deadline_client, monkeypatch)
    f = drive(warp_model.cfg, [0.0], seed=42)[0]
    try:
        r = _post(deadline_client, warp_model, f, "slow-engine")
    finally:
        release.set()
    assert (r.status_code, r.json()["error"]["code"]) == (504, "timeout"), r.text
    assert deadline_client.get("/v1/sessions/slow-engine").status_code == 404


# --------------------------------------------------------------------------- one failing frame fails alone


def test_a_batch_that_fails_reruns_job_by_job_and_only_the_bad_frame_errors(warp_model, client_factory, monkeypatch):
    """Two requests share a batch; the engine fails on one frame: the other gets exactly a lone run's plan."""
    client = client_factory(warp_model.model_dir, max_batch_size=2, max_queue_delay_ms=10_000.0)
    engine = client.app.state.service.engine
    good_frame, bad_frame = drive(warp_model.cfg, [0.0], seed=43)[0], drive(warp_model.cfg, [7.0], seed=44)[0]
    original, sizes = engine.run_batch, []

    def fails_on_one_frame(jobs):
        sizes.append(len(jobs))
        if any(job.frame.timestamp == bad_frame.timestamp for job in jobs):
            raise RuntimeError("onnxruntime failed on one frame")
        return original(jobs)

    monkeypatch.setattr(engine, "run_batch", fails_on_one_frame)
    replies: dict[str, object] = {}
    threads = [
        threading.Thread(target=lambda sid=sid, f=f: replies.__setitem__(sid, _post(client, warp_model, f, sid)))
        for sid, f in (("good", good_frame), ("bad", bad_frame))
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sizes == [2, 1, 1], sizes  # the shared batch, then each job alone
    bad, good_reply = replies["bad"], replies["good"]
    assert (bad.status_code, bad.json()["error"]["code"]) == (500, "internal")
    assert good_reply.status_code == 200, good_reply.text
    monkeypatch.setattr(engine, "run_batch", original)
    alone = _post(client, warp_model, good_frame, "alone").json()["results"][0]
    together = good_reply.json()["results"][0]
    assert together["final_waypoints"] == alone["final_waypoints"] and together["prior_waypoints"] == alone["prior_waypoints"]
    assert client.get("/v1/sessions/bad").status_code == 404


# --------------------------------------------------------------------------- one session-id rule, one bearer check


def test_a_too_long_session_id_is_told_so_everywhere(strict, warp_model):
    client, _ = strict
    long_id = "x" * 200
    body = {"frames": [good(strict, warp_model, session_id=long_id)]}
    r = client.post("/v1/plan", json=body)
    assert (r.status_code, r.json()["error"]["code"], r.json()["error"]["field"]) == (422, "bad_session_id", "frames[0].session_id")
    assert "too long" in r.json()["error"]["message"]
    for method in ("get", "delete"):
        r = getattr(client, method)(f"/v1/sessions/{long_id}")
        assert (r.status_code, r.json()["error"]["code"]) == (422, "bad_session_id")
        assert "too long" in r.json()["error"]["message"], r.text
    for kind in ("stream", "watch"):
        with client.websocket_connect(f"/v1/sessions/{long_id}/{kind}") as ws:
            error = json.loads(ws.receive_text())["error"]
            assert error["code"] == "bad_session_id" and "too long" in error["message"]
            assert ws.receive()["code"] == 1008


def test_the_stream_takes_the_key_as_the_watch_does(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, api_key="k3y")
    f = drive(warp_model.cfg, [0.0], seed=45)[0]
    message = json.dumps(frame_json(f, warp_model.cameras))
    with client.websocket_connect("/v1/sessions/k/stream?token=wrong") as ws:
        assert json.loads(ws.receive_text())["error"]["code"] == "unauthorized"
    for url, headers in (("/v1/sessions/k/stream?token=k3y", {}), ("/v1/sessions/k2/stream", {"Authorization": "Bearer k3y"})):
        with client.websocket_connect(url, headers=headers) as ws:
            ws.send_text(message)
            assert "final_waypoints" in json.loads(ws.receive_text())


# --------------------------------------------------------------------------- each route declares the errors it can give


def test_openapi_declares_per_route_errors(strict):
    client, _ = strict
    paths = client.get("/openapi.json").json()["paths"]
    declared = {(path, method): {int(code) for code in op["responses"] if code != "200"} for path, ops in paths.items() for method, op in ops.items()}
    assert declared[("/healthz", "get")] == set()
    assert declared[("/metrics", "get")] == set()
    assert declared[("/readyz", "get")] == {503}
    assert declared[("/v1/model", "get")] == {401}
    assert declared[("/v1/sessions", "get")] == {401}
    assert declared[("/v1/sessions/{session_id}", "get")] == {401, 404, 422}
    assert declared[("/v1/sessions/{session_id}", "delete")] == {401, 404, 422, 503, 504}
    for path in ("/v1/plan", "/plan"):
        assert {400, 401, 408, 409, 413, 415, 422, 503, 504} <= declared[(path, "post")]
    error = {"$ref": "#/components/schemas/ErrorResponse"}
    assert paths["/v1/plan"]["post"]["responses"]["409"]["content"]["application/json"]["schema"] == error


def test_the_manifest_accessors_the_service_reads(warp_model):
    """What the service takes from the model config comes through typed accessors, with one default each."""
    from dataclasses import replace

    m = warp_model.manifest
    bev = m.config["bev"]
    assert m.bev_range == (tuple(bev["x_range"]), tuple(bev["y_range"]))
    assert m.waypoint_steps == m.config["head"]["fut_steps"] == 6
    assert m.waypoint_times_s == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    assert m.can_bus_wrap_yaw is m.config["can_bus_wrap_yaw"]
    older = replace(m, config={})  # a config from before these fields
    assert older.bev_range == ((-30.0, 30.0), (-15.0, 15.0)) and older.can_bus_wrap_yaw is True
    assert older.waypoint_steps == 6  # the head graph's step axis
