"""nuScenes replay on a generated nuScenes-format fixture (``nuscenes_fixture.py``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from clients.replay import l2_by_horizon, replay, scene_frames
from resworld_data.nuscenes import NuScenesFormatError, NuScenesTables, can_bus_ego_status, future_offsets, quaternion_matrix, resize_crop
from resworld_data.nuscenes.tables import transform
from clients.sdk import APIError, ResWorldClient
from resworld.geometry import command_from_future, rigid_inverse
from tests.clients.conftest import API_KEY
from tests.data.nuscenes_fixture import CAMERAS, SCENE_NAME, T0_US, Drive, write_fixture

NUM_SAMPLES = 8


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    return write_fixture(tmp_path_factory.mktemp("nuscenes"), num_samples=NUM_SAMPLES, image_wh=(320, 180))


@pytest.fixture(scope="module")
def tables(fixture):
    return NuScenesTables(fixture.root, fixture.version)


@pytest.fixture(scope="module")
def frames(tables, model_info):
    return list(scene_frames(tables, SCENE_NAME, model_info, "replay-test", image_format="png"))


# --------------------------------------------------------------------------- pieces


def test_resize_crop_follows_the_released_pipeline():
    pixels, post_rot, post_tran = resize_crop(np.zeros((900, 1600, 3), np.uint8), (256, 704))
    assert pixels.shape == (256, 704, 3)
    np.testing.assert_allclose(post_rot, np.diag([0.44, 0.44, 1.0]))
    np.testing.assert_allclose(post_tran, [0.0, -140.0, 0.0])  # resized to 704x396, bottom 256 rows kept
    image = np.zeros((180, 320, 3), np.uint8)
    image[-1] = 255  # the bottom row survives the crop
    pixels, post_rot, post_tran = resize_crop(image, (96, 256))
    assert pixels.shape == (96, 256, 3) and post_rot[0, 0] == pytest.approx(0.8) and post_tran[1] == -48.0
    assert pixels[-1].mean() > 100 and pixels[0].mean() == 0
    with pytest.raises(ValueError, match="fewer"):
        resize_crop(np.zeros((50, 400, 3), np.uint8), (96, 256))


def test_quaternions_and_transforms():
    yaw = 0.7
    rot = quaternion_matrix([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    np.testing.assert_allclose(rot, [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]], atol=1e-12)
    t = transform([1, 2, 3], [0.5, -0.5, 0.5, -0.5])  # nuScenes front camera: OpenCV axes -> ego
    np.testing.assert_allclose(t[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # camera z (optical axis) = ego x
    np.testing.assert_allclose(t[:3, :3] @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # camera x (right) = ego -y
    assert t[:3, 3].tolist() == [1, 2, 3]


def test_future_offsets_and_command():
    def pose(x, y, yaw):
        p = np.eye(4)
        p[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        p[:2, 3] = [x, y]
        return p

    start = pose(10.0, 5.0, np.pi / 2)  # heading global +y
    straight = [pose(10.0, 5.0 + 2.0 * k, np.pi / 2) for k in range(1, 7)]
    offsets, valid = future_offsets(start, straight)
    np.testing.assert_allclose(offsets, [[0.0, 2.0]] * 6, atol=1e-12)  # planning frame: y forward
    assert valid.all() and command_from_future(offsets) == 2
    left = [pose(10.0 - 0.5 * k * k, 5.0 + 2.0 * k, np.pi / 2) for k in range(1, 7)]  # drifting to global -x = ego left
    offsets, _ = future_offsets(start, left)
    assert np.cumsum(offsets, 0)[-1, 0] == pytest.approx(-18.0) and command_from_future(offsets) == 1
    offsets, valid = future_offsets(start, straight[:2])  # two samples left in the scene
    assert valid.tolist() == [True, True, False, False, False, False] and np.all(offsets[2:] == 0)


def test_l2_by_horizon():
    gt = np.tile([[0.0, 2.0]], (6, 1))
    pred = np.cumsum(gt, 0)
    assert l2_by_horizon(pred, gt) == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0}
    shifted = l2_by_horizon(pred + [1.0, 0.0], gt)
    assert all(v == pytest.approx(1.0) for v in shifted.values())
    growing = l2_by_horizon(pred + np.arange(1, 7)[:, None] * [0.0, 1.0], gt)
    assert growing["1s"] == pytest.approx(1.5) and growing["3s"] == pytest.approx(3.5)


def test_tables_keyframes_and_errors(tables, fixture):
    scene = tables.scene(SCENE_NAME)
    samples = tables.samples(scene)
    assert [s["timestamp"] for s in samples] == fixture.sample_utimes
    keys = tables.keyframe_data(samples[1])
    assert set(keys) == set(CAMERAS) | {"LIDAR_TOP"}  # the sweeps tied to this sample are not keyframes
    assert all(sd["filename"].startswith("samples/") for sd in keys.values())
    with pytest.raises(NuScenesFormatError, match=SCENE_NAME):
        tables.scene("scene-9999")
    with pytest.raises(NuScenesFormatError, match="v1.0-trainval"):
        NuScenesTables(fixture.root, "v1.0-trainval")


def test_can_bus_pick_follows_the_converter(fixture):
    msgs = fixture.can_bus
    status = can_bus_ego_status(msgs, T0_US)  # messages every 50 ms from T0 - 250 ms; first strictly later: k = 6
    np.testing.assert_allclose(status, [0.06, 0.0, 9.81, 0.0, 0.0, fixture.drive.yaw_rate, fixture.drive.speed_mps, 0.0, 0.0])
    assert can_bus_ego_status(None, T0_US) is None
    np.testing.assert_allclose(can_bus_ego_status(msgs, 10**18)[:3], msgs[-1]["accel"])


# --------------------------------------------------------------------------- frames of the fixture


def test_frames_geometry(frames, tables, fixture, model_info):
    assert len(frames) == NUM_SAMPLES
    assert [f.timestamp for f in frames] == pytest.approx([0.5 * i for i in range(NUM_SAMPLES)])
    assert [f.frame.reset for f in frames] == [True] + [False] * (NUM_SAMPLES - 1)
    assert [f.full_future for f in frames] == [i + 6 < NUM_SAMPLES for i in range(NUM_SAMPLES)]
    f = frames[0]
    assert list(f.frame.cameras) == model_info.cameras
    sample = tables.samples(tables.scene(SCENE_NAME))[0]
    sd = tables.keyframe_data(sample)
    key = tables.ego_pose(sd["CAM_FRONT_LEFT"])
    np.testing.assert_allclose(f.frame.ego_to_global, key)
    # the key camera's cam_to_ego is its calibration; the others carry the ego motion between their timestamps
    np.testing.assert_allclose(f.frame.cameras["CAM_FRONT_LEFT"].cam_to_ego, tables.sensor_to_ego(sd["CAM_FRONT_LEFT"]), atol=1e-9)
    back = f.frame.cameras["CAM_BACK_RIGHT"]
    expected = rigid_inverse(key) @ tables.ego_pose(sd["CAM_BACK_RIGHT"]) @ tables.sensor_to_ego(sd["CAM_BACK_RIGHT"])
    np.testing.assert_allclose(back.cam_to_ego, expected, atol=1e-9)
    moved = np.linalg.norm(np.asarray(back.cam_to_ego)[:3, 3] - tables.sensor_to_ego(sd["CAM_BACK_RIGHT"])[:3, 3])
    assert moved == pytest.approx(fixture.drive.speed_mps * 0.06, rel=0.05)  # 60 ms apart at 5 m/s
    np.testing.assert_allclose(back.intrinsics, tables.intrinsics(sd["CAM_BACK_RIGHT"]))
    np.testing.assert_allclose(back.post_rot, np.diag([0.8, 0.8, 1.0]))
    np.testing.assert_allclose(back.post_tran, [0.0, -48.0, 0.0])
    np.testing.assert_allclose(f.frame.ego_status[6:], [fixture.drive.speed_mps, 0.0, 0.0])
    # the logged future of a gentle left curve at 5 m/s: ~2.5 m forward per step, drifting left, "straight"
    assert np.all(np.abs(f.gt_offsets[:, 1] - 2.5) < 0.05) and np.cumsum(f.gt_offsets, 0)[-1, 0] < 0
    assert f.command == 2 and f.frame.command == 2


def test_sharp_turn_commands_left(tmp_path, model_info):
    fx = write_fixture(tmp_path, num_samples=7, image_wh=(256, 144), drive=Drive(speed_mps=8.0, yaw_rate=0.4), with_can_bus=False)
    first = next(scene_frames(NuScenesTables(fx.root), SCENE_NAME, model_info, "turn"))
    assert first.full_future and first.command == 1 and first.frame.ego_status is None


# --------------------------------------------------------------------------- against the service


def test_cli_replays_the_fixture_and_prints_l2(server, fixture, tmp_path, capsys):
    from resworld_cli import main

    out = tmp_path / "replay.json"
    rc = main(["replay-nuscenes", "--dataroot", str(fixture.root), "--nuscenes-version", fixture.version, "--scene", SCENE_NAME,
               "--url", server.url, "--api-key", API_KEY, "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert f"mean L2 over 2 of {NUM_SAMPLES} frames" in text
    data = json.loads(out.read_text())
    assert data["scored_frames"] == 2 and len(data["frames"]) == NUM_SAMPLES
    assert all(math.isfinite(v) and v >= 0 for v in data["mean_l2"].values())
    assert data["frames"][0]["l2"] is not None and data["frames"][-1]["l2"] is None
    with ResWorldClient(server.url, api_key=API_KEY) as client:  # the session was deleted afterwards
        with pytest.raises(APIError) as err:
            client.get_session(data["session_id"])
    assert err.value.status == 404


def test_websocket_replay_equals_http(server, tables):
    with ResWorldClient(server.url, api_key=API_KEY, encoding="msgpack") as client:
        http = replay(client, tables, SCENE_NAME, "http", image_format="png", max_frames=4)
        ws = replay(client, tables, SCENE_NAME, "ws", image_format="png", max_frames=4)
    assert [f.index for f in ws.frames] == [0, 1, 2, 3]
    for a, b in zip(http.frames, ws.frames):
        np.testing.assert_allclose(a.final_waypoints, b.final_waypoints, atol=1e-6)
        assert (a.l2 is None) == (b.l2 is None)
    assert http.frames[0].stand_ins == 2 and http.frames[2].stand_ins == 0  # history at 0.5 s and 1.0 s found
    assert http.mean_l2() == pytest.approx(ws.mean_l2())


def test_cli_lists_scenes(fixture, capsys):
    from resworld_cli import main

    assert main(["replay-nuscenes", "--dataroot", str(fixture.root)]) == 0
    assert capsys.readouterr().out.split() == [SCENE_NAME]
