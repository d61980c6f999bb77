"""Synthetic dataset: write -> read round trip, byte determinism, samples, CLI, no torch."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from resworld_data.world import DatasetFormatError, Scene, SynthDataset, write_dataset
import resworld_cli as cli

from .world_helpers import SMALL_WORLD, TINY_RENDER

REPO = Path(__file__).resolve().parents[2]
FRAMES = 4


def _write(out: Path, **kw) -> dict:
    args = dict(num_scenes=2, seed=11, frames_per_scene=FRAMES, render=TINY_RENDER, world=SMALL_WORLD)
    args.update(kw)
    return write_dataset(out, **args)


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "ds"
    _write(out)
    return out


def test_same_seed_same_bytes(dataset_dir: Path, tmp_path: Path) -> None:
    _write(tmp_path / "again")
    first, second = _hashes(dataset_dir), _hashes(tmp_path / "again")
    assert len(first) == 2 * (FRAMES * 6 + 3) + 1  # images, arrays, depth, scene.json per scene; index
    assert first == second
    _write(tmp_path / "other", seed=12)
    other = _hashes(tmp_path / "other")
    assert other["scene-0000/CAM_FRONT/000000.png"] != first["scene-0000/CAM_FRONT/000000.png"]


def test_round_trip_equals_the_generated_frames(dataset_dir: Path) -> None:
    ds = SynthDataset(dataset_dir)
    assert ds.scene_ids == ["scene-0000", "scene-0001"]
    assert ds.split("train") == ["scene-0000"] and ds.split("val") == ["scene-0001"]
    assert len(ds) == 2 * FRAMES
    assert ds.index["seed"] == 11 and ds.index["scenes"][1]["seed"] == [11, 1]
    scene = Scene.generate((11, 1), SMALL_WORLD, duration_s=(FRAMES - 1) * 0.5)
    for i in range(FRAMES):
        want = scene.frame(i, "keyframe", TINY_RENDER)
        got = ds.frame("scene-0001", i)
        np.testing.assert_array_equal(got.images, want.images)  # PNG is lossless
        np.testing.assert_allclose(got.depth, want.depth, rtol=1e-3)  # stored as float16
        for name in ("intrinsics", "cam_to_ego", "post_rot", "post_tran", "ego_to_global", "ego_status",
                     "can_bus_row", "gt_future", "gt_future_valid", "agent_boxes", "agent_valid", "agent_class",
                     "agent_ids", "agent_boxes_now"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
            assert getattr(got, name).dtype == getattr(want, name).dtype, name
        assert (got.scene_id, got.index, got.tick, got.command, got.camera_names) == (
            "scene-0001", want.index, want.tick, want.command, want.camera_names)
        assert got.timestamp == want.timestamp
    assert [f.index for f in ds.frames("val")] == list(range(FRAMES))


def test_samples_stand_in_for_missing_history(dataset_dir: Path) -> None:
    ds = SynthDataset(dataset_dir)
    first = ds.sample("scene-0000", 0)
    assert [f.index for f in first.frames] == [0, 0, 0] and first.stand_in == (False, True, True)
    np.testing.assert_array_equal(first.can_bus()[:, [0, 1, 2, 17]], 0.0)  # no motion w.r.t. itself
    second = ds.sample("scene-0000", 1)
    assert [f.index for f in second.frames] == [1, 0, 1] and second.stand_in == (False, False, True)
    third = ds.sample("scene-0000", 3)
    assert [f.index for f in third.frames] == [3, 2, 1] and not any(third.stand_in)
    assert third.images.shape == (3, 6, TINY_RENDER.height, TINY_RENDER.width, 3)
    cams = third.cameras_to_current()
    assert cams.shape == (3, 6, 4, 4)
    np.testing.assert_allclose(cams[0], third.current.cam_to_ego, atol=1e-12)
    assert len(list(ds.samples(require_future=True))) == 0  # 4 keyframes never hold 6 future steps
    assert len(list(ds.samples(split="train"))) == FRAMES


def test_12hz_jpeg_dataset_through_the_cli(tmp_path: Path) -> None:
    out = tmp_path / "fast"
    rc = cli.main(["synth", "--scenes", "1", "--seed", "5", "--out", str(out), "--frames-per-scene", "8",
                   "--height", "16", "--width", "44", "--image-format", "jpeg", "--frame-rate-hz", "12", "--quiet"])
    assert rc == 0
    index = json.loads((out / "index.json").read_text())
    assert index["rate"] == "12hz" and index["frame_interval_s"] == pytest.approx(1 / 12)
    assert index["splits"] == {"train": ["scene-0000"], "val": []}
    ds = SynthDataset(out)
    f = ds.frame("scene-0000", 7)
    assert f.images.shape == (6, 16, 44, 3) and f.tick == 7 and not f.is_keyframe
    assert (out / "scene-0000" / "CAM_BACK" / "000007.jpg").is_file()
    sample = ds.sample("scene-0000", 7)  # history 0.5 s = 6 frames back
    assert [g.index for g in sample.frames] == [7, 1, 7] and sample.stand_in == (False, False, True)


def test_reader_rejects_other_directories(tmp_path: Path) -> None:
    with pytest.raises(DatasetFormatError):
        SynthDataset(tmp_path)
    (tmp_path / "index.json").write_text('{"format": "something-else"}')
    with pytest.raises(DatasetFormatError):
        SynthDataset(tmp_path)


def test_world_imports_and_runs_without_torch(tmp_path: Path) -> None:
    code = r"""
import importlib.abc, sys
BLOCKED = {"torch", "onnx", "onnxruntime", "fastapi"}
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is blocked in this test")
        return None
sys.meta_path.insert(0, Blocker())
import resworld_data.world as w
from resworld_data.world import cli
from resworld_cli import main
cfg = w.WorldConfig(grid_size=(2, 2), num_vehicles=2, num_parked=2, num_pedestrians=2, warmup_s=0.5)
frame = w.Scene.generate(0, cfg, duration_s=1.0).frame(1, render=w.RenderConfig(height=16, width=44))
assert frame.images.shape == (6, 16, 44, 3)
rc = main(["synth", "--scenes", "1", "--seed", "0", "--out", sys.argv[1], "--frames-per-scene", "1",
           "--height", "16", "--width", "44", "--quiet"])
assert rc == 0
w.SynthDataset(sys.argv[1]).frame("scene-0000", 0)
loaded = BLOCKED & {m.split(".")[0] for m in sys.modules}
assert not loaded, loaded
print("ok")
"""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "ds")], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"
