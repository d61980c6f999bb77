"""The runtime side (manifest, loader, custom-op kernel, offline pipeline) runs where torch cannot be imported."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import importlib.abc, json, sys

class BlockTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError(f"torch is blocked in this process ({name})")
        return None

sys.meta_path.insert(0, BlockTorch())
try:
    import torch  # noqa: F401
    raise SystemExit("the blocker did not work")
except ImportError:
    pass

import numpy as np
from resworld_runtime.loader import RuntimeOptions, load_model
from resworld_runtime.offline import plan_offline

def feeds_for(graph, batch, rng):
    feeds = {}
    for t in graph.inputs:
        shape = [batch if d == "batch" else d for d in t.shape]
        if t.dtype == "uint8":
            feeds[t.name] = rng.integers(0, 256, shape).astype(np.uint8)
        elif t.dtype == "int64":
            feeds[t.name] = rng.integers(0, 3, shape).astype(np.int64)
        elif shape[-2:] in ([4, 4], [3, 3]):
            eye = np.eye(shape[-1], dtype=np.float32)
            feeds[t.name] = np.broadcast_to(eye, shape).copy()
        else:
            feeds[t.name] = rng.normal(size=shape).astype(np.float32)
    return feeds

report = {}
rng = np.random.default_rng(0)
for model_dir in sys.argv[1:]:
    runtime = load_model(model_dir, RuntimeOptions(intra_op_threads=1))
    shapes = {}
    for name, graph in runtime.manifest.graphs.items():
        out = runtime.run(name, **feeds_for(graph, 2, rng))
        shapes[name] = {k: list(v.shape) for k, v in out.items()}
    m = runtime.manifest
    t, n, h, w = m.num_frames, len(m.cameras), m.image_height, m.image_width
    eye4 = np.broadcast_to(np.eye(4), (1, t, n, 4, 4)).copy()
    k = np.broadcast_to(np.array([[200.0, 0, w / 2], [0, 200.0, h / 2], [0, 0, 1]]), (1, t, n, 3, 3)).copy()
    poses = np.broadcast_to(np.eye(4), (1, t, 4, 4)).copy()
    poses[0, :, 0, 3] = [0.0, -3.0, -6.0][:t]
    plan = plan_offline(
        runtime.run, m.config,
        images=rng.integers(0, 256, (1, t, n, h, w, 3)).astype(np.uint8), intrinsics=k, cam_to_ego=eye4,
        post_rot=np.broadcast_to(np.eye(3), (1, t, n, 3, 3)).copy(), post_tran=np.zeros((1, t, n, 3)),
        ego_to_global=poses, can_bus=np.zeros((1, t, 18), np.float32), command=np.array([2]),
    )
    shapes["plan"] = list(plan["final_trajectory"].shape)
    report[model_dir] = shapes
report["torch_loaded"] = any(name == "torch" or name.startswith("torch.") for name in sys.modules)
print(json.dumps(report))
"""


def test_runtime_loads_and_runs_without_torch(export_tiny):
    dirs = [str(export_tiny("warp", "gridsample").model_dir), str(export_tiny("warp", "custom").model_dir)]
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, *dirs], cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report.pop("torch_loaded") is False
    for shapes in report.values():
        assert shapes["image_stage"]["frustum"][0] == 2
        assert shapes["head"]["final_trajectory"] == [2, 3, 6, 2]
        assert shapes["plan"] == [1, 3, 6, 2]
