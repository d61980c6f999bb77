"""nuScenes inputs exactly as the released pipeline builds them: CAN-bus [3:7], its pose,
the command rule, lossless pixels; checked against values worked out here, not by the
project's geometry code."""

from __future__ import annotations

import io
import math
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from clients.replay import scene_frames
from resworld_data.nuscenes import NuScenesTables, resize_crop
from resworld_data.nuscenes.samples import released_samples
from resworld_runtime.manifest import Manifest, ManifestError
from model.config import get_config
from resworld.geometry import can_bus_row, command_from_future
from service.validation import InputSpec, prepare_frame
from tests.data.nuscenes_fixture import CAMERAS, SCENE_NAME, T0_US, Drive, lidar_lateral, rotation_from_quaternion, write_fixture

HW = (96, 256)
INFO = SimpleNamespace(cameras=CAMERAS, image_height=HW[0], image_width=HW[1])  # what scene_frames reads of ModelInfo


def pose_of(rot: np.ndarray, xyz=(10.0, -4.0, 0.5)) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, xyz
    return pose


# --------------------------------------------------------------------------- CAN-bus [3:7]


def test_released_orientation_is_w_four_times_with_the_logged_sign():
    # yaw 2.5 rad about z: q = (cos 1.25, 0, 0, sin 1.25) = (0.315322362, 0, 0, 0.948984619)
    yaw_pose = pose_of([[math.cos(2.5), -math.sin(2.5), 0.0], [math.sin(2.5), math.cos(2.5), 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(can_bus_row(yaw_pose, rotation="released")[3:7], [0.315322362] * 4, atol=1e-9)
    np.testing.assert_allclose(can_bus_row(yaw_pose, rotation="quaternion")[3:7], [0.315322362, 0, 0, 0.948984619], atol=1e-9)
    # a general rotation logged with w < 0: the released entries keep the log's sign
    logged = np.array([-0.42, 0.17, -0.31, 0.835])
    logged = logged / np.linalg.norm(logged)
    pose = pose_of(rotation_from_quaternion(*logged))
    row = can_bus_row(pose, rotation="released", logged_wxyz=logged)
    np.testing.assert_allclose(row[3:7], [logged[0]] * 4, atol=1e-12)
    assert row[3] < 0
    # without the log a matrix carries no sign: w >= 0, as the quaternion convention
    np.testing.assert_allclose(can_bus_row(pose, rotation="released")[3:7], [-logged[0]] * 4, atol=1e-9)
    np.testing.assert_allclose(can_bus_row(pose, rotation="quaternion", logged_wxyz=logged)[3:7], -logged, atol=1e-9)
    with pytest.raises(ValueError, match="can_bus_rotation"):
        can_bus_row(pose, rotation="wxyz")


def test_every_builder_honours_the_convention():
    from export import specs
    from export.specs import offline_inputs

    rng = np.random.default_rng(0)
    released, ours = get_config("official").replace(num_frames=2), get_config("tiny")
    for build in (specs.head_inputs, offline_inputs):
        can = build(released, 2, rng)["can_bus"]
        assert np.all(can[..., 3:7] == can[..., 3:4]) and np.all(can[..., 3] > 0)
        can = build(ours, 2, rng)["can_bus"]
        np.testing.assert_allclose(np.linalg.norm(can[..., 3:7], axis=-1), 1.0, atol=1e-6)  # a unit quaternion


def test_manifest_carries_the_convention_and_old_manifests_mean_quaternion():
    def manifest(config: dict) -> dict:
        graph = {"file": "g.onnx", "sha256": "0" * 64, "inputs": [], "outputs": []}
        return {
            "model_name": "m", "model_version": "1", "config": config, "temporal_mode": "warp", "num_frames": 3,
            "history_spacing_s": 0.5, "history_tolerance_s": 0.15, "step_s": 0.5, "cameras": CAMERAS, "image_height": 96,
            "image_width": 256, "normalisation": {}, "graphs": {n: graph for n in ("image_stage", "bev_stage", "head")},
            "opset": 18, "deform_op": "gridsample", "weights_source": "x", "trained": True, "weights_sha256": "0" * 64,
            "format_version": 1,
        }  # fmt: skip

    old = get_config("tiny").to_dict()
    del old["can_bus_rotation"]
    assert Manifest.from_dict(manifest(old)).can_bus_rotation == "quaternion"
    assert Manifest.from_dict(manifest(get_config("official").to_dict())).can_bus_rotation == "released"
    with pytest.raises(ManifestError, match="can_bus_rotation"):
        Manifest.from_dict(manifest({**old, "can_bus_rotation": "wxyz"}))


def test_shipped_tiny_model_records_the_true_quaternion():
    from pathlib import Path

    from model.checkpoint import read_checkpoint

    cfg, _, _ = read_checkpoint(Path(__file__).resolve().parents[2] / "weights" / "tiny.safetensors")
    assert cfg.can_bus_rotation == "quaternion"


# --------------------------------------------------------------------------- the replay's frames


@pytest.fixture(scope="module")
def negated(tmp_path_factory):
    """A tree whose ego_pose records hold -q (w < 0)."""
    fx = write_fixture(tmp_path_factory.mktemp("negated"), num_samples=3, image_wh=(320, 180), negate_ego_rotation=True)
    return fx, NuScenesTables(fx.root, fx.version)


def test_can_bus_comes_from_the_lidar_record_with_its_sign(negated):
    fx, tables = negated
    frames = list(scene_frames(tables, SCENE_NAME, INFO, "released"))
    samples = released_samples(tables, SCENE_NAME, get_config("official").to_dict())
    spec = InputSpec(tuple(CAMERAS), HW, 10**6, can_bus_rotation="released")
    for i, (f, s) in enumerate(zip(frames, samples)):
        t = (fx.sample_utimes[i] - T0_US) / 1e6  # LIDAR_TOP is logged at the sample time
        yaw = fx.drive.yaw0 + fx.drive.yaw_rate * t
        w = -math.cos(yaw / 2)  # the record's sign (negated fixture)
        assert f.frame.can_bus_pose.rotation == pytest.approx([w, 0.0, 0.0, -math.sin(yaw / 2)])
        np.testing.assert_allclose(f.frame.can_bus_pose.translation, fx.drive.pose(t)[:3, 3])
        np.testing.assert_allclose(s["can_bus"][0, 3:7], [w] * 4, atol=1e-7)
        np.testing.assert_allclose(s["can_bus"][0, 16], yaw, atol=1e-6)
        # the service builds the same row from the frame (the key camera's pose is 30 ms earlier)
        row = prepare_frame(f.frame, spec, "frames[0]").frame.can_bus_row
        np.testing.assert_allclose(row[3:7], [w] * 4, atol=1e-12)
        np.testing.assert_allclose(row[:3], fx.drive.pose(t)[:3, 3], atol=1e-9)
        assert np.abs(np.asarray(f.frame.ego_to_global)[:2, 3] - fx.drive.pose(t)[:2, 3]).max() > 0.05
    # the history rows keep their own absolute [3:7]; differences go to the older row, the oldest's are zero
    np.testing.assert_allclose(samples[2]["can_bus"][1, 3:7], [-math.cos((fx.drive.yaw0 + fx.drive.yaw_rate * 0.5) / 2)] * 4, atol=1e-7)
    np.testing.assert_allclose(samples[2]["can_bus"][2, [0, 1, 2, 17]], 0.0)


def test_command_follows_the_lidar_origin_where_the_rules_disagree(tmp_path):
    # a left curve whose ego origin ends 1.9 m left after 3 s: "straight" by the ego rule;
    # the LiDAR origin, ~1 m further ahead, swings past 2 m: "left" by the released rule
    speed, target = 5.0, 1.9
    lo, hi = 1e-3, 0.5
    for _ in range(60):  # bisection on r (1 - cos(3 w)) = 1.9, r = v / w
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if speed / mid * (1 - math.cos(3 * mid)) < target else (lo, mid)
    drive = Drive(speed_mps=speed, yaw_rate=lo)
    lateral = lidar_lateral(drive, 0.0, 3.0)
    assert -2.3 < lateral < -2.0  # the two rules straddle the threshold
    fx = write_fixture(tmp_path, num_samples=7, image_wh=(256, 144), drive=drive, with_can_bus=False)
    tables = NuScenesTables(fx.root)
    first = next(scene_frames(tables, SCENE_NAME, INFO, "turn"))
    assert np.cumsum(first.gt_offsets, 0)[-1, 0] == pytest.approx(-target, abs=1e-6)
    assert command_from_future(first.gt_offsets) == 2  # the ego-origin rule
    assert first.command == 1 and first.frame.command == 1 and first.command_rule == "lidar"
    samples = released_samples(tables, SCENE_NAME, get_config("official").to_dict(), max_frames=1)
    assert int(samples[0]["command"]) == 1


def test_without_a_lidar_keyframe_the_ego_rule_applies(tmp_path):
    import json

    fx = write_fixture(tmp_path, num_samples=7, image_wh=(256, 144), drive=Drive(speed_mps=8.0, yaw_rate=0.4), with_can_bus=False)
    path = fx.root / fx.version / "sample_data.json"
    lidar = {c["token"] for c in json.loads((fx.root / fx.version / "calibrated_sensor.json").read_text()) if not c["camera_intrinsic"]}
    path.write_text(json.dumps([sd for sd in json.loads(path.read_text()) if sd["calibrated_sensor_token"] not in lidar]))
    first = next(scene_frames(NuScenesTables(fx.root), SCENE_NAME, INFO, "turn"))
    assert first.command_rule == "ego" and first.command == command_from_future(first.gt_offsets) == 1


def test_replay_pixels_are_lossless_by_default(negated):
    fx, tables = negated
    frame = next(scene_frames(tables, SCENE_NAME, INFO, "pixels")).frame
    sample = tables.samples(tables.scene(SCENE_NAME))[0]
    sd = tables.keyframe_data(sample)
    for name in CAMERAS:
        with Image.open(fx.root / sd[name]["filename"]) as img:
            expected, _, _ = resize_crop(img, HW)
        data = frame.cameras[name].image
        assert data.startswith(b"\x89PNG")
        np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")), expected)
