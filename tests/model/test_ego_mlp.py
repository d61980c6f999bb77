"""The ego-status MLP baseline: the feature rule, its samples, training and the weights file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from model.ego_mlp import EgoMLP as TorchEgoMLP
from model.ego_mlp import EgoMLPConfig, TrainConfig, l2_table, learning_rate, predict, save_npz, train_ego_mlp
from resworld.geometry import can_bus_matrix, can_bus_row
from resworld_data.ego_status import (
    EGO_FEATURE_DIMS,
    FEATURE_NAMES,
    dataset_scene_seeds,
    ego_features,
    ego_samples,
)
from resworld_data.world import RenderConfig, Scene, SynthDataset, write_dataset
from resworld_data.ego_mlp import EgoMLP


@pytest.fixture(scope="module")
def samples():
    """Every keyframe of one 5 s scene (11 samples, the last ones without a full future)."""
    return ego_samples([Scene.generate((0, 0), duration_s=5.0)])


def _worked_can_bus() -> np.ndarray:
    """The ego heads north (yaw 90 deg): global +y is ego forward, global -x is ego left."""
    cb = np.zeros((3, 18))
    cb[0, 0:3] = [0.0, 5.0, 0.0]
    cb[1, 0:3] = [-1.0, 4.0, 0.0]
    cb[:, 3:7] = [0.7071, 0.0, 0.0, 0.7071]
    cb[2, 0:3] = [1000.0, -2000.0, 3.0]  # never a real value (the oldest row has no differences): ignored
    cb[:, 16] = np.pi / 2
    cb[0, 17], cb[1, 17] = 10.0, 350.0  # the second unwrapped: -10 deg
    cb[0, 7:10] = [1.0, 0.5, 0.0]
    cb[0, 12] = 0.2
    cb[:, 13] = [10.0, 8.0, 6.0]
    return cb


def test_features_of_a_known_can_bus_are_the_worked_values():
    f = ego_features(_worked_can_bus(), 1)
    assert f.shape == (EGO_FEATURE_DIMS,) == (len(FEATURE_NAMES),) and f.dtype == np.float32
    got = dict(zip(FEATURE_NAMES, f.tolist()))
    yaw_step = np.radians(10.0) / 0.25
    expected = {
        "step0_forward": 1.0, "step0_left": 0.0,  # 5 m forward / 5 m
        "step1_forward": 0.8, "step1_left": 0.2,  # global (-1, 4): 4 m forward, 1 m left
        "yaw_step0": yaw_step, "yaw_step1": -yaw_step,
        "row0_accel_x": 0.5, "row0_accel_y": 0.25, "row0_rot_rate_z": 0.4,
        "row0_vel_x": 1.0, "row1_vel_x": 0.8, "row2_vel_x": 0.6,
        "command_right": 0.0, "command_left": 1.0, "command_straight": 0.0,
    }
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, abs=1e-6), name
    others = [v for name, v in got.items() if name not in expected]
    assert others == [0.0] * (EGO_FEATURE_DIMS - len(expected))


def _path_can_bus(world_yaw: float, world_xy: tuple[float, float]) -> np.ndarray:
    """A turning, braking ego's three frames, placed in the world by a rigid transform."""
    c, s = np.cos(world_yaw), np.sin(world_yaw)
    rows = []
    for x, y, heading, speed in [(9.0, 1.0, 0.3, 8.0), (5.0, 0.2, 0.15, 9.0), (0.0, 0.0, 0.0, 10.0)]:
        pose = np.eye(4)
        h = heading + world_yaw
        pose[:2, :2] = [[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]]
        pose[:2, 3] = [c * x - s * y + world_xy[0], s * x + c * y + world_xy[1]]
        rows.append(can_bus_row(pose, np.array([-2.0, 2.4, 0, 0, 0, 0.3, speed, 0, 0])))
    return can_bus_matrix(np.stack(rows))


def test_features_do_not_depend_on_where_the_world_puts_the_ego():
    base = ego_features(_path_can_bus(0.0, (0.0, 0.0)), 2)
    for yaw, xy in [(2.0, (300.0, -120.0)), (-3.0, (-50.0, 75.0)), (np.pi, (1e3, 1e3))]:
        np.testing.assert_allclose(ego_features(_path_can_bus(yaw, xy), 2), base, atol=2e-5)
    assert base[FEATURE_NAMES.index("step0_forward")] > 0.7  # the path is really there


def test_features_refuse_bad_inputs():
    cb = _worked_can_bus()
    with pytest.raises(ValueError, match="can_bus must have shape"):
        ego_features(cb[:2], 0)
    with pytest.raises(ValueError, match="non-finite"):
        ego_features(np.where(np.eye(3, 18, dtype=bool), np.nan, cb), 0)
    for bad in (3, -1, True, 1.0):
        with pytest.raises(ValueError, match="command"):
            ego_features(cb, bad)


def test_samples_equal_the_written_datasets(tmp_path):
    write_dataset(tmp_path, num_scenes=1, seed=3, frames_per_scene=8, render=RenderConfig(height=8, width=16),
                  write_depth=False)
    ds = SynthDataset(tmp_path)
    got = ego_samples([(3, 0)], duration_s=3.5)
    assert len(got) == 8 and got.scene_ids == ("scene-3-0",)
    for i in range(8):
        sample = ds.sample("scene-0000", i)
        np.testing.assert_array_equal(got.can_bus[i], sample.can_bus())
        np.testing.assert_array_equal(got.offsets[i], sample.current.gt_future)
        np.testing.assert_array_equal(got.valid[i], sample.current.gt_future_valid)
        assert got.command[i] == sample.current.command
        np.testing.assert_array_equal(got.features[i], ego_features(sample.can_bus(), sample.current.command))
    np.testing.assert_array_equal(got.full_future, [True, True] + [False] * 6)  # 3.5 s: two frames see 3 s ahead


def test_dataset_scene_seeds_follow_the_datasets_split():
    assert dataset_scene_seeds(0, 80, "train") == [(0, i) for i in range(64)]
    assert dataset_scene_seeds(0, 80, "val") == [(0, i) for i in range(64, 80)]
    with pytest.raises(ValueError, match="split"):
        dataset_scene_seeds(0, 80, "test")


def test_training_a_few_steps_reduces_the_loss_and_is_seeded(samples):
    torch.set_num_threads(1)
    recipe = TrainConfig(steps=150, batch_size=8, warmup_steps=10, seed=3)
    model, losses = train_ego_mlp(samples, recipe, EgoMLPConfig(hidden=(32, 32)))
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:3])
    _, again = train_ego_mlp(samples, recipe, EgoMLPConfig(hidden=(32, 32)))
    assert again == losses
    other_seed = TrainConfig(steps=150, batch_size=8, warmup_steps=10, seed=4)
    _, other = train_ego_mlp(samples, other_seed, EgoMLPConfig(hidden=(32, 32)))
    assert other != losses


def test_learning_rate_warms_up_then_decays_to_five_percent():
    cfg = TrainConfig(steps=100, lr=1.0, warmup_steps=10)
    assert learning_rate(cfg, 0) == pytest.approx(1 / 3)
    assert learning_rate(cfg, 10) == pytest.approx(1.0)
    assert learning_rate(cfg, 100) == pytest.approx(0.05)


def test_saved_weights_give_torchs_outputs_in_numpy(samples, tmp_path):
    torch.set_num_threads(1)
    model, _ = train_ego_mlp(samples, TrainConfig(steps=20, batch_size=8, seed=0), EgoMLPConfig(hidden=(16, 24)))
    path = save_npz(model, tmp_path / "w.npz", {"train_scenes": [[0, 0]], "val_l2": {"vad": 1.5}})
    loaded = EgoMLP.load(path)
    assert loaded.meta["hidden"] == [16, 24] and loaded.meta["train_scenes"] == [[0, 0]]
    assert loaded.meta["val_l2"] == {"vad": 1.5}
    expected = predict(model, samples.features)
    got = np.stack([loaded.plan(cb, int(c)) for cb, c in zip(samples.can_bus, samples.command)])
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)
    assert np.abs(expected).max() > 1e-3  # not a comparison of zeros
    with np.load(path) as z:
        assert z["net.0.weight"].dtype == np.float32 and z["net.0.weight"].shape == (16, EGO_FEATURE_DIMS)
    again = save_npz(model, tmp_path / "again.npz", {"train_scenes": [[0, 0]], "val_l2": {"vad": 1.5}})
    assert again.read_bytes() == path.read_bytes()  # the same model and meta write the same bytes


def test_save_refuses_bad_meta(tmp_path):
    model = TorchEgoMLP(EgoMLPConfig(hidden=(8, 8)))
    with pytest.raises(ValueError, match="'hidden'"):
        save_npz(model, tmp_path / "w.npz", {"hidden": [64, 64]})
    with pytest.raises(ValueError, match="JSON-able"):
        save_npz(model, tmp_path / "w.npz", {"seeds": {1, 2}})
    with pytest.raises(ValueError, match="JSON-able"):
        save_npz(model, tmp_path / "w.npz", {"val_l2": float("nan")})
    assert not (tmp_path / "w.npz").exists()
    saved = json.loads(np.load(save_npz(model, tmp_path / "ok.npz", {}))["meta"].tobytes())
    assert saved["format"] == "resworld-ego-mlp" and saved["feature_names"] == list(FEATURE_NAMES)


def test_l2_table_styles():
    gt = np.zeros((1, 6, 2))
    pred = np.zeros((1, 6, 2))
    pred[0, :, 1] = np.arange(1, 7)  # distances 1..6
    table = l2_table(pred, gt)
    assert table["uniad"] == {"1s": 2.0, "2s": 4.0, "3s": 6.0, "avg": 4.0}
    assert table["vad"] == {"1s": 1.5, "2s": 2.5, "3s": 3.5, "avg": 2.5}
