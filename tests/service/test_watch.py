"""The watch hub (bounded queues, drop counting, watcher limit), the watch message parts,
the engine's heatmap, and ``WS /v1/sessions/{id}/watch`` on an in-process app."""

from __future__ import annotations

import asyncio
import base64
import json

import numpy as np
import pytest
import simplejpeg

from service.errors import Unavailable
from service.watch import WatchHub, block_mean, heatmap_payload, planning_xy, thumbnail
from tests.conftest import pose
from tests.service.conftest import drive, frame_json, metric

# --------------------------------------------------------------------------- the hub


def test_a_full_queue_drops_its_oldest_frames_and_counts_them():
    drops = []
    hub = WatchHub(max_watchers=4, queue_frames=2, on_drop=lambda: drops.append(1))
    w = hub.open("car")
    hub.publish([("car", "f1"), ("car", "f2"), ("car", "f3"), ("other", "x")])  # type: ignore[list-item]
    assert len(w) == 2 and w.dropped == 1 and len(drops) == 1
    assert [w.poll(), w.poll(), w.poll()] == ["f2", "f3", None]


def test_publish_reaches_every_watcher_of_the_session_only():
    hub = WatchHub(max_watchers=4, queue_frames=8)
    a, b, c = hub.open("car"), hub.open("car"), hub.open("bus")
    assert hub.publish([("car", "f1")]) == 2  # type: ignore[list-item]
    assert (a.poll(), b.poll(), c.poll()) == ("f1", "f1", None)
    assert hub.watchers("car") == 2 and hub.count == 3


def test_the_watcher_limit_refuses_then_frees_a_slot_on_close():
    hub = WatchHub(max_watchers=2, queue_frames=1)
    first = hub.open("a")
    hub.open("b")
    with pytest.raises(Unavailable) as refused:
        hub.open("c")
    assert refused.value.code == "too_many_watchers" and refused.value.status == 503
    hub.close(first)
    hub.close(first)  # idempotent
    assert not hub.watching("a") and hub.watching("b")
    hub.open("c")
    assert hub.count == 2


def test_a_zero_limit_refuses_every_watcher():
    with pytest.raises(Unavailable):
        WatchHub(max_watchers=0, queue_frames=1).open("a")


def test_next_waits_for_a_published_frame():
    async def scenario() -> str:
        hub = WatchHub(max_watchers=1, queue_frames=1)
        w = hub.open("car")
        waiting = asyncio.ensure_future(w.next())
        await asyncio.sleep(0)  # let it block on the empty queue
        assert not waiting.done()
        hub.publish([("car", "f1")])  # type: ignore[list-item]
        return await asyncio.wait_for(waiting, 5)

    assert asyncio.run(scenario()) == "f1"


# --------------------------------------------------------------------------- message parts


def test_planning_xy_is_x_right_y_forward():
    current = pose(100.0, 50.0, np.pi / 2)  # heading global +y
    behind = pose(100.0, 46.0, np.pi / 2)  # 4 m behind
    right = pose(102.0, 50.0, np.pi / 2)  # global +x is the car's right when it heads +y
    np.testing.assert_allclose(planning_xy(current, behind), [0.0, -4.0], atol=1e-9)
    np.testing.assert_allclose(planning_xy(current, right), [2.0, 0.0], atol=1e-9)


def test_block_mean_keeps_small_maps_and_averages_large_ones():
    small = np.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(block_mean(small, 64), small)
    big = np.ones((100, 130))
    big[:2, :3] = 7.0
    out = block_mean(big, 64)
    assert out.shape == (50, 44)  # 100 / 2, ceil(130 / 3)
    assert out[0, 0] == 7.0 and out[1, 1] == 1.0
    np.testing.assert_allclose(out[:, -1], 1.0)  # the short last block is averaged over what it holds


def test_heatmap_is_laid_out_forward_up_left_first():
    # rows follow ego y (left) over -15..15, columns ego x (forward) over -30..30 (docs/model.md)
    rows, cols = 30, 60
    norm = np.zeros((rows, cols), np.float32)
    norm[25, 50] = 3.0  # ego y = +10.5 (left), ego x = +20.5 (forward): planning (-10.5, 20.5)
    norm[0, 0] = 1.0
    out = heatmap_payload(norm, (-30.0, 30.0), (-15.0, 15.0))
    assert out["shape"] == [cols, rows] and out["min"] == 0.0 and out["max"] == 3.0
    assert out["extent_m"] == {"x": [-15.0, 15.0], "y": [-30.0, 30.0]}
    cells = np.frombuffer(base64.b64decode(out["data"]), np.uint8).reshape(out["shape"])
    r, c = np.unravel_index(np.argmax(cells), cells.shape)
    assert cells[r, c] == 255
    # row 0 is the forward-most band, column 0 the left-most: the cell centre in planning metres
    x = out["extent_m"]["x"][0] + (c + 0.5) * 30.0 / rows
    y = out["extent_m"]["y"][1] - (r + 0.5) * 60.0 / cols
    assert (x, y) == (-10.5, 20.5)
    assert cells[-1, -1] == 85  # ego (x, y) = (-29.5, -14.5): rear right, 1/3 of the range


def test_heatmap_of_a_flat_map_is_zero():
    out = heatmap_payload(np.full((4, 4), 2.0), (-30, 30), (-15, 15))
    assert set(base64.b64decode(out["data"])) == {0}


def test_thumbnail_halves_a_tiny_image_and_is_a_jpeg():
    image = np.zeros((96, 256, 3), np.uint8)
    image[:, :128] = (250, 10, 10)
    thumb = thumbnail(image)
    assert (thumb["width"], thumb["height"]) == (128, 48)
    pixels = simplejpeg.decode_jpeg(base64.b64decode(thumb["jpeg"]))
    assert pixels.shape == (48, 128, 3)
    assert pixels[24, 10, 0] > 200 and pixels[24, 120, 0] < 60 + 200 and pixels[24, 120, 1] < 60


# --------------------------------------------------------------------------- the engine's heatmap


def test_engine_heatmap_only_when_wanted_and_equal_to_the_bev_norm(any_model):
    from resworld_runtime.loader import load_model
    from service.engine import Engine, PlanJob

    engine = Engine(load_model(any_model.model_dir))
    frame = engine.dummy_frame()
    rng = np.random.default_rng(0)
    frame = type(frame)(**{**frame.__dict__, "images": rng.integers(0, 256, frame.images.shape, dtype=np.uint8)})
    plain, watched = engine.run_batch(
        [PlanJob(frame, [None] * (engine.num_frames - 1)), PlanJob(frame, [None] * (engine.num_frames - 1), want_heatmap=True)]
    )
    assert plain.heatmap is None
    bev_shape = any_model.manifest.graphs["head"].inputs[0].shape[-2:]
    assert watched.heatmap.shape == tuple(int(s) for s in bev_shape)
    assert np.isfinite(watched.heatmap).all() and watched.heatmap.max() > 0
    if any_model.mode == "warp":  # slot 0 of the head input is the new frame's bev, which warp caches
        expected = np.sqrt(np.square(watched.cached.features.astype(np.float64)).sum(axis=0))
        np.testing.assert_allclose(watched.heatmap, expected, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- the websocket


def _frames_message(ws) -> dict:
    while True:
        msg = json.loads(ws.receive_text())
        if msg.get("type") == "frame" or "error" in msg:
            return msg


def test_watch_pushes_each_committed_frame_with_everything_the_page_draws(client_factory, warp_model):
    client = client_factory(warp_model.model_dir)
    frames = drive(warp_model.cfg, [0.0, 0.5, 1.0], seed=3)
    with client.websocket_connect("/v1/sessions/car-w/watch") as ws:
        hello = json.loads(ws.receive_text())
        assert (hello["type"], hello["known"]) == ("hello", False)  # no such session yet: the watch waits for it
        assert client.get("/v1/sessions").json()["sessions"] == []
        for i, f in enumerate(frames):
            reply = client.post("/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, "car-w")]}).json()["results"][0]
            msg = _frames_message(ws)
            assert msg["timestamp"] == f.timestamp and msg["final_waypoints"] == reply["final_waypoints"]
            assert msg["prior_waypoints"] == reply["prior_waypoints"] and set(msg["modes"]) == {"right", "left", "straight"}
            assert msg["modes"][msg["command"]]["final_waypoints"] == reply["final_waypoints"]
            assert msg["history"] == reply["history"] and msg["dropped_frames"] == 0
            assert [t["camera"] for t in msg["thumbnails"]] == warp_model.cameras
            assert msg["heatmap"]["shape"] == [32, 32] and msg["heatmap"]["extent_m"] == {"x": [-15.0, 15.0], "y": [-30.0, 30.0]}
            assert len(msg["cached_ego"]) == i + 1
            for slot, h in zip(msg["history"]["frames"][1:], msg["ego_history"][1:]):
                used = next(g for g in frames if g.timestamp == slot["timestamp"])
                assert h["stand_in"] == slot["stand_in"]
                if not h["stand_in"]:
                    np.testing.assert_allclose(h["xy"], planning_xy(f.pose, used.pose), atol=1e-9)
        listed = client.get("/v1/sessions").json()["sessions"]
        assert listed == [{"session_id": "car-w", "last_timestamp": 1.0, "history_length": 3, "watchers": 1, "held_here": True}]
        assert metric(client, "resworld_watchers") == 1.0
    # a replayed frame commits nothing and pushes nothing; the reset frame is pushed
    with client.websocket_connect("/v1/sessions/car-w/watch") as ws:
        json.loads(ws.receive_text())
        client.post("/v1/plan", json={"frames": [frame_json(frames[-1], warp_model.cameras, "car-w")]})
        client.post("/v1/plan", json={"frames": [frame_json(frames[0], warp_model.cameras, "car-w", reset=True)]})
        msg = _frames_message(ws)
        assert msg["timestamp"] == 0.0 and msg["history"]["reset_reason"] == "client_reset"
    with client.websocket_connect("/v1/sessions/car-w/watch") as again:
        assert json.loads(again.receive_text())["known"] is True


def test_watch_limit_and_auth(client_factory, warp_model):
    client = client_factory(warp_model.model_dir, api_key="k3y", max_watchers=1)
    with client.websocket_connect("/v1/sessions/a/watch") as ws:
        assert json.loads(ws.receive_text())["error"]["code"] == "unauthorized"
    with client.websocket_connect("/v1/sessions/a/watch?token=k3y") as first:
        assert json.loads(first.receive_text())["type"] == "hello"
        with client.websocket_connect("/v1/sessions/b/watch", headers={"Authorization": "Bearer k3y"}) as second:
            assert json.loads(second.receive_text())["error"]["code"] == "too_many_watchers"
            closed = second.receive()
            assert closed["type"] == "websocket.close" and closed["code"] == 1013
    assert client.get("/v1/sessions").status_code == 401
    assert client.get("/v1/sessions", headers={"Authorization": "Bearer k3y"}).status_code == 200
    assert metric(client, "resworld_failures_total", reason="too_many_watchers") == 1.0


def test_viewer_serves_its_own_files_only(client_factory, warp_model):
    client = client_factory(warp_model.model_dir, ready=False)
    page = client.get("/viewer?session_id=x")
    assert page.status_code == 200 and 'data-testid="bev"' in page.text
    assert "http" not in page.text.replace("http-equiv", "")  # nothing loaded from outside the service
    assert client.get("/viewer/static/viewer.js").headers["content-type"].startswith("text/javascript")
    assert client.get("/viewer/static/__init__.py").status_code == 404
