"""One seed, one world: the files ``resworld synth`` writes do not depend on the rate or
the number of frames, and ``Scene.generate`` with ``index.json``'s seed rule rebuilds them.

Runs the real command on the default world (1 scene, a few frames, tiny images) and
compares the files on disk.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from resworld_data.world import RenderConfig, Scene, SynthDataset, WorldConfig
import resworld_cli as cli

HEIGHT, WIDTH = 24, 64
SEED = 5
KEYFRAMES = 4  # keyframes 0..3 = ticks 0, 6, 12, 18
# per-frame arrays that describe the world (index and the padding width differ by stream)
WORLD_ARRAYS = ("tick", "timestamp", "is_keyframe", "command", "ego_to_global", "ego_status", "can_bus_row",
                "gt_future", "gt_future_valid")
AGENT_ARRAYS = ("agent_boxes", "agent_valid", "agent_boxes_now", "agent_class", "agent_ids")


def _synth(out: Path, rate: str, frames: int) -> Path:
    rate_hz = {"keyframe": "2", "12hz": "12"}[rate]
    argv = ["synth", "--scenes", "1", "--seed", str(SEED), "--out", str(out), "--frame-rate-hz", rate_hz,
            "--frames-per-scene", str(frames), "--height", str(HEIGHT), "--width", str(WIDTH), "--quiet"]
    assert cli.main(argv) == 0
    return out


def _arrays(root: Path) -> dict[str, np.ndarray]:
    with np.load(root / "scene-0000" / "arrays.npz") as z:
        return {k: z[k] for k in z.files}


def _frames_at_ticks(root: Path, ticks: list[int]) -> list[int]:
    """Frame indices of ``ticks`` in a written scene."""
    meta = json.loads((root / "scene-0000" / "scene.json").read_text())
    by_tick = {f["tick"]: f["index"] for f in meta["frames"]}
    return [by_tick[t] for t in ticks]


def _assert_same_frames(a: Path, a_idx: list[int], b: Path, b_idx: list[int]) -> None:
    """Frames ``a_idx`` of dataset ``a`` equal frames ``b_idx`` of ``b``: arrays bit for bit, images, depth."""
    arr_a, arr_b = _arrays(a), _arrays(b)
    for key in WORLD_ARRAYS:
        np.testing.assert_array_equal(arr_a[key][a_idx], arr_b[key][b_idx], err_msg=key)
    for i, j in zip(a_idx, b_idx):
        n = int(arr_a["agent_count"][i])
        assert n == int(arr_b["agent_count"][j])
        for key in AGENT_ARRAYS:
            x, y = arr_a[key][i], arr_b[key][j]
            x, y = (x[:, :n], y[:, :n]) if x.ndim >= 2 and key != "agent_boxes_now" else (x[:n], y[:n])
            np.testing.assert_array_equal(x, y, err_msg=key)
    ds_a, ds_b = SynthDataset(a), SynthDataset(b)
    for i, j in zip(a_idx, b_idx):
        fa, fb = ds_a.frame("scene-0000", i), ds_b.frame("scene-0000", j)
        assert fa.images.tobytes() == fb.images.tobytes(), f"images of tick {fa.tick}"
        assert fa.depth.tobytes() == fb.depth.tobytes(), f"depth of tick {fa.tick}"


@pytest.fixture(scope="module")
def keyframe_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _synth(tmp_path_factory.mktemp("kf") / "ds", "keyframe", KEYFRAMES)


def test_12hz_keyframes_equal_the_2hz_files(keyframe_run: Path, tmp_path: Path) -> None:
    # 6 x as many frames, as the defaults (40 keyframes, 240 frames at 12 Hz): the 12 Hz
    # scene runs 5 ticks past the last keyframe, so the two scenes differ in length
    fast = _synth(tmp_path / "fast", "12hz", 6 * KEYFRAMES)
    ticks = [6 * k for k in range(KEYFRAMES)]
    _assert_same_frames(keyframe_run, list(range(KEYFRAMES)), fast, _frames_at_ticks(fast, ticks))
    # and the 12 Hz frames between keyframes are not copies: the world moves
    arrays = _arrays(fast)
    assert not np.array_equal(arrays["ego_to_global"][1], arrays["ego_to_global"][0])


def test_a_longer_run_starts_with_the_shorter_one(keyframe_run: Path, tmp_path: Path) -> None:
    longer = _synth(tmp_path / "longer", "keyframe", 2 * KEYFRAMES)
    # the last keyframes of the short run see fewer future steps inside the scene, so
    # compare the world (poses, status, images) on all and the ground truth where both
    # runs have the whole 3 s future
    a, b = _arrays(keyframe_run), _arrays(longer)
    for key in ("ego_to_global", "ego_status", "can_bus_row", "tick", "timestamp"):
        np.testing.assert_array_equal(a[key], b[key][:KEYFRAMES], err_msg=key)
    ds_a, ds_b = SynthDataset(keyframe_run), SynthDataset(longer)
    for i in range(KEYFRAMES):
        fa, fb = ds_a.frame("scene-0000", i), ds_b.frame("scene-0000", i)
        assert fa.images.tobytes() == fb.images.tobytes(), f"images of keyframe {i}"
        valid = fa.gt_future_valid
        np.testing.assert_array_equal(fa.gt_future[valid], fb.gt_future[valid])
        np.testing.assert_array_equal(fa.agent_boxes[valid], fb.agent_boxes[valid])


def test_scene_generate_with_the_index_seed_rule_rebuilds_the_files(keyframe_run: Path) -> None:
    index = json.loads((keyframe_run / "index.json").read_text())
    assert index["scene_seed_rule"].startswith("Scene.generate(seed=(seed, scene_index)")
    world = WorldConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in index["world_config"].items()})
    scene = Scene.generate((index["seed"], 0), world, duration_s=index["duration_s"])
    render = RenderConfig(height=index["height"], width=index["width"])
    arrays = _arrays(keyframe_run)
    for i in range(KEYFRAMES):
        frame = scene.frame(i, "keyframe", render)
        np.testing.assert_array_equal(frame.ego_to_global, arrays["ego_to_global"][i])
        np.testing.assert_array_equal(frame.gt_future, arrays["gt_future"][i])
        png = np.asarray(Image.open(keyframe_run / "scene-0000" / "CAM_FRONT" / f"{i:06d}.png").convert("RGB"))
        assert png.tobytes() == frame.images[frame.camera_names.index("CAM_FRONT")].tobytes()
    # the world of the default 20 s scene is the same one: poses agree tick for tick
    default = Scene.generate((index["seed"], 0))
    for tick in arrays["tick"]:
        np.testing.assert_array_equal(default.ego_to_global(int(tick)), scene.ego_to_global(int(tick)))
