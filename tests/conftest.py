"""Shared test helpers: a plausible 6-camera rig, k + 1 frames of inputs (numpy), tiny exports.

``export_tiny(mode, deform_op)`` is the one cache of seeded random-init tiny exports
for the whole run: every test directory (export, service, deploy, model) asks it,
so each (temporal mode, deform op) is exported once per session, not once per
directory (an export is most of a minute of torch.onnx on 2 cores).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: see resworld_cli/__init__.py

import numpy as np  # noqa: E402
import pytest  # noqa: E402

RIG_YAWS_DEG = (55.0, 0.0, -55.0, 110.0, 180.0, -110.0)  # FL, F, FR, BL, B, BR


def rig(num_cams: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics (N, 3, 3) and cam_to_ego (N, 4, 4) of a ring of cameras (70 deg HFOV)."""
    focal = width / (2 * np.tan(np.radians(35.0)))
    k = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]], dtype=np.float32)
    intrinsics = np.repeat(k[None], num_cams, 0)
    cams = np.zeros((num_cams, 4, 4))
    for i, yaw in enumerate(np.radians(RIG_YAWS_DEG[:num_cams])):
        fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        cams[i, :3, :3] = np.stack([right, down, fwd], axis=1)
        cams[i, :3, 3] = [1.0 * np.cos(yaw), 0.5 * np.sin(yaw), 1.6]
        cams[i, 3, 3] = 1.0
    return intrinsics, cams.astype(np.float32)


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:2, 3] = [x, y]
    return t


def make_inputs(cfg, batch: int = 1, frames: int | None = None, seed: int = 0) -> dict[str, np.ndarray]:
    """Offline inputs for ``ResWorld.forward`` as numpy arrays, frames [t, t-1, ...].

    The ego drives forward ~4 m per frame with a slight turn; images are random.
    """
    rng = np.random.default_rng(seed)
    t = frames or cfg.num_frames
    n, h, w = cfg.image.num_cams, cfg.image.height, cfg.image.width
    k, cams = rig(n, h, w)
    poses = np.zeros((batch, t, 4, 4))
    for b in range(batch):
        x0, y0, yaw0 = rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(0, 2 * np.pi)
        for f in range(t):
            back = 4.0 * f
            yaw = yaw0 - 0.05 * f
            poses[b, f] = pose(x0 - back * np.cos(yaw), y0 - back * np.sin(yaw), yaw)
    from resworld.geometry import can_bus_matrix, can_bus_row

    can = np.stack([can_bus_matrix(np.stack([can_bus_row(poses[b, f], rng.normal(size=9)) for f in range(t)])) for b in range(batch)])
    return {
        "images": rng.integers(0, 256, (batch, t, n, h, w, 3), dtype=np.uint8),
        "intrinsics": np.broadcast_to(k, (batch, t, n, 3, 3)).copy(),
        "cam_to_ego": np.broadcast_to(cams, (batch, t, n, 4, 4)).copy(),
        "post_rot": np.broadcast_to(np.eye(3, dtype=np.float32), (batch, t, n, 3, 3)).copy(),
        "post_tran": np.zeros((batch, t, n, 3), dtype=np.float32),
        "ego_to_global": poses,
        "can_bus": can.astype(np.float32),
        "command": rng.integers(0, 3, (batch,)).astype(np.int64),
    }


@pytest.fixture
def inputs_factory():
    return make_inputs


@dataclass
class TinyExport:
    """A real ``export.exporter.export_model`` run (its own validation included) of the
    seeded random-init tiny model; the PyTorch model it came from stays as the reference."""

    mode: str
    deform_op: str
    model_dir: Path
    cfg: Any  # model.config.ResWorldConfig
    model: Any  # model.network.ResWorld, eval mode, unpatched
    manifest: Any  # resworld_runtime.manifest.Manifest

    @property
    def cameras(self) -> list[str]:
        return list(self.manifest.cameras)


@pytest.fixture(scope="session")
def export_tiny(tmp_path_factory, worker_id):  # worker_id: pytest-xdist's fixture, "master" without workers
    """``export_tiny(mode="warp", deform_op="gridsample") -> TinyExport``, made on first use, shared by every test.

    Under pytest-xdist the workers share one export per key: the first worker to ask
    exports it under a file lock in the run's common temporary root, the others load
    its manifest and rebuild the same seeded PyTorch model (cheap). The exports are
    read only: a test that changes files copies the directory first.
    """
    import torch  # a dependency of the test environment: missing, the tests fail, not skip
    from filelock import FileLock

    from export.exporter import export_model
    from model.config import get_config
    from model.network import ResWorld
    from resworld_runtime.manifest import Manifest

    # every worker's basetemp sits in one run directory; a lone run uses its own basetemp
    root = tmp_path_factory.getbasetemp() if worker_id == "master" else tmp_path_factory.getbasetemp().parent
    cache: dict[tuple[str, str], TinyExport] = {}

    def _export(mode: str = "warp", deform_op: str = "gridsample") -> TinyExport:
        key = (mode, deform_op)
        if key not in cache:
            cfg = get_config("tiny").replace(flags__temporal_mode=mode)
            torch.manual_seed(0)
            model = ResWorld(cfg).eval()
            out = root / f"tiny-export-{mode}-{deform_op}"
            with FileLock(str(out) + ".lock"):
                if (out / "manifest.json").is_file():
                    manifest = Manifest.load(out)
                else:
                    manifest = export_model(cfg, out, model=model, seed=0, deform_op=deform_op, log=None)
            cache[key] = TinyExport(mode, deform_op, out, cfg, model, manifest)
        return cache[key]

    return _export

