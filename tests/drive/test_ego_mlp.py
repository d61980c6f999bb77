"""The numpy ego-status planner and the shipped ``weights/ego_mlp.npz``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from resworld.geometry import can_bus_matrix, can_bus_row
from resworld_data.ego_status import EGO_FEATURE_DIMS, FEATURE_VERSION
from resworld_data.ego_mlp import EgoMLP, EgoMLPFormatError, default_weights_path

STRAIGHT = 2


@pytest.fixture(scope="module")
def shipped() -> EgoMLP:
    return EgoMLP.load(default_weights_path())


def _steady_can_bus(speed: float, yaw: float = 0.7) -> np.ndarray:
    """Three frames 0.5 s apart of an ego holding ``speed`` on a straight road heading ``yaw``."""
    rows = []
    for k in range(3):  # t, t-0.5 s, t-1.0 s
        pose = np.eye(4)
        pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        pose[:2, 3] = np.array([np.cos(yaw), np.sin(yaw)]) * (100.0 - speed * 0.5 * k)
        rows.append(can_bus_row(pose, np.array([0, 0, 0, 0, 0, 0, speed, 0, 0], dtype=np.float64)))
    return can_bus_matrix(np.stack(rows))


def test_shipped_weights_load_and_are_small(shipped):
    path = default_weights_path()
    assert path.name == "ego_mlp.npz" and path.stat().st_size < 64_000
    meta = shipped.meta
    assert meta["feature_version"] == FEATURE_VERSION and meta["in_features"] == EGO_FEATURE_DIMS
    assert [w.shape[0] for w in shipped.weights[:-1]] == meta["hidden"]
    assert meta["data"]["dataset_seed"] == 0 and [0, 64] in meta["data"]["val_scenes"]
    assert not set(map(tuple, meta["data"]["train_scenes"])) & set(map(tuple, meta["data"]["val_scenes"]))
    # it learned something: held-out L2 well below constant velocity's
    l2 = meta["val_l2"]
    assert l2["ego_mlp"]["vad"]["avg"] < 0.5 * l2["constant_velocity"]["vad"]["avg"]


def test_a_stopped_ego_plans_near_zero_and_a_cruising_one_drives_on(shipped):
    stopped = shipped.plan(_steady_can_bus(0.0), STRAIGHT)
    assert stopped.shape == (6, 2) and stopped.dtype == np.float64
    assert np.abs(stopped[:2]).max() < 0.5  # 1 s
    assert np.abs(stopped).max() < 1.0  # 3 s: at most a creep (a red light may turn green)
    cruising = shipped.plan(_steady_can_bus(10.0), STRAIGHT)
    assert 25.0 < cruising[-1, 1] < 35.0 and abs(cruising[-1, 0]) < 1.5  # ~10 m/s forward, x right
    assert np.all(np.diff(cruising[:, 1]) > 0)


def test_commands_turn_the_plan_their_way(shipped):
    right, left = shipped.plan(_steady_can_bus(8.0), 0), shipped.plan(_steady_can_bus(8.0), 1)
    assert right[-1, 0] > 1.0 and left[-1, 0] < -1.0  # planning frame: x right


def test_plans_are_bit_reproducible(shipped):
    cb = _steady_can_bus(7.3)
    first = shipped.plan(cb, STRAIGHT)
    assert np.array_equal(first, shipped.plan(cb.copy(), STRAIGHT))
    assert np.array_equal(first, EgoMLP.load(default_weights_path()).plan(cb, STRAIGHT))


def test_bad_inputs_raise_naming_the_field(shipped):
    cb = _steady_can_bus(5.0)
    for bad in (cb[0], cb[:2], cb[:, :17], cb[None]):
        with pytest.raises(ValueError, match=r"can_bus must have shape \(3, 18\)"):
            shipped.plan(bad, STRAIGHT)
    with pytest.raises(ValueError, match="can_bus has non-finite"):
        shipped.plan(np.full((3, 18), np.inf), STRAIGHT)
    for bad in (3, -1, True, 2.0, "straight"):
        with pytest.raises(ValueError, match="command"):
            shipped.plan(cb, bad)


def _write(path, arrays: dict, meta: dict) -> None:
    np.savez(path, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)


def test_foreign_weights_files_are_refused(shipped, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.npz"):
        EgoMLP.load(tmp_path / "nowhere.npz")
    arrays = {f"net.{2 * i}.{kind}": a for i, (w, b) in enumerate(zip(shipped.weights, shipped.biases))
              for kind, a in (("weight", w), ("bias", b))}
    _write(tmp_path / "old.npz", arrays, {**shipped.meta, "feature_version": FEATURE_VERSION + 1})
    with pytest.raises(EgoMLPFormatError, match="feature_version"):
        EgoMLP.load(tmp_path / "old.npz")
    bad = {**arrays, "net.2.weight": arrays["net.2.weight"][:, :-1], "extra": np.zeros(1)}
    del bad["net.0.bias"]
    _write(tmp_path / "bad.npz", bad, shipped.meta)
    with pytest.raises(EgoMLPFormatError, match=r"missing \['net.0.bias'\], unexpected \['extra'\], mis-shaped \['net.2.weight"):
        EgoMLP.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "plain.npz", x=np.zeros(3))
    with pytest.raises(EgoMLPFormatError, match="no 'meta' entry"):
        EgoMLP.load(tmp_path / "plain.npz")
