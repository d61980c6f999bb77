"""Fixtures of the service tests: tiny exported models, synthetic drives, request builders.

The exports are real (``export.exporter.export_model`` of a seeded random-init tiny
model, warp and project), from the session's one export cache (``export_tiny`` in
tests/conftest.py). The PyTorch model each export came from stays in memory as the
offline reference. Images are PNG (lossless), so the service and the offline model
see the same pixels.
"""

from __future__ import annotations

import base64
import io
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from tests.conftest import TinyExport

with warnings.catch_warnings():  # starlette's TestClient nags about its httpx transport once, at import
    warnings.simplefilter("ignore")
    import fastapi.testclient  # noqa: F401

ROOT = Path(__file__).resolve().parents[2]
SPACING_S = 0.5
TOLERANCE_S = 0.15


# --------------------------------------------------------------------------- exported models


@pytest.fixture(scope="session")
def warp_model(export_tiny) -> TinyExport:
    return export_tiny("warp")


@pytest.fixture(scope="session")
def project_model(export_tiny) -> TinyExport:
    return export_tiny("project")


@pytest.fixture(scope="session", params=["warp", "project"])
def any_model(request) -> TinyExport:
    return request.getfixturevalue(f"{request.param}_model")


# --------------------------------------------------------------------------- synthetic drives


@dataclass
class DriveFrame:
    timestamp: float
    command: int
    pose: np.ndarray  # (4, 4) float64 ego-to-global
    images: np.ndarray  # (N, H, W, 3) uint8
    intrinsics: np.ndarray  # (N, 3, 3) float32-exact float64
    cam_to_ego: np.ndarray  # (N, 4, 4)
    post_rot: np.ndarray  # (N, 3, 3)
    post_tran: np.ndarray  # (N, 3)
    ego_status: np.ndarray  # (9,)
    pngs: list[bytes] = field(default_factory=list)


def f32_exact(a: np.ndarray) -> np.ndarray:
    """Values that survive float32 unchanged, so offline (float32 tensors) and service (JSON floats) agree bitwise."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def png_bytes(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def drive(cfg: Any, timestamps: list[float], seed: int = 0, speed_mps: float = 8.0, yaw_rate: float = 0.1) -> list[DriveFrame]:
    """A car on a gentle curve, a fixed camera rig, fresh random images per frame."""
    from export.specs import camera_rig
    from tests.conftest import pose

    rng = np.random.default_rng(seed)
    rig = {k: f32_exact(v) for k, v in camera_rig(cfg, rng).items()}
    n, h, w = cfg.image.num_cams, cfg.image.height, cfg.image.width
    x0, y0, yaw0 = rng.uniform(-200, 200, 2).tolist() + [rng.uniform(0, 2 * np.pi)]
    frames = []
    for t in timestamps:
        yaw = yaw0 + yaw_rate * t
        p = pose(x0 + speed_mps * t * np.cos(yaw0), y0 + speed_mps * t * np.sin(yaw0), yaw)
        images = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
        frames.append(
            DriveFrame(
                timestamp=float(t),
                command=int(rng.integers(0, 3)),
                pose=p,
                images=images,
                intrinsics=rig["intrinsics"],
                cam_to_ego=rig["cam_to_ego"],
                post_rot=rig["post_rot"],
                post_tran=rig["post_tran"],
                ego_status=f32_exact(rng.normal(0, 1, 9)),
                pngs=[png_bytes(im) for im in images],
            )
        )
    return frames


def frame_json(f: DriveFrame, cameras: list[str], session_id: str | None = None, **extra: Any) -> dict[str, Any]:
    """A frame as a JSON-ready dict (base64 PNGs)."""
    out: dict[str, Any] = {
        "timestamp": f.timestamp,
        "command": f.command,
        "ego_to_global": f.pose.tolist(),
        "ego_status": f.ego_status.tolist(),
        "cameras": {
            name: {
                "image": base64.b64encode(f.pngs[i]).decode(),
                "intrinsics": f.intrinsics[i].tolist(),
                "cam_to_ego": f.cam_to_ego[i].tolist(),
                "post_rot": f.post_rot[i].tolist(),
                "post_tran": f.post_tran[i].tolist(),
            }
            for i, name in enumerate(cameras)
        },
    }
    if session_id is not None:
        out["session_id"] = session_id
    out.update(extra)
    return out


def frame_msgpack(f: DriveFrame, cameras: list[str], session_id: str | None = None, raw: bool = False, **extra: Any) -> dict[str, Any]:
    """The same frame for a msgpack body: bytes stay bytes (PNG, or raw pixels with ``raw``)."""
    out = frame_json(f, cameras, session_id, **extra)
    for i, name in enumerate(cameras):
        cam = out["cameras"][name]
        if raw:
            del cam["image"]
            cam["pixels"] = {"shape": list(f.images[i].shape), "data": f.images[i].tobytes()}
        else:
            cam["image"] = f.pngs[i]
    return out


# --------------------------------------------------------------------------- the offline reference


def choose_slots(frames: list[DriveFrame], i: int, num_frames: int, spacing: float = SPACING_S, tol: float = TOLERANCE_S) -> list[int]:
    """Brute force: for slot j the earlier frame nearest t - j * spacing within tol, else i itself."""
    t = frames[i].timestamp
    slots = [i]
    for j in range(1, num_frames):
        target = t - j * spacing
        best = min(range(i), key=lambda k: (abs(frames[k].timestamp - target), -k), default=None)
        slots.append(best if best is not None and abs(frames[best].timestamp - target) <= tol + 1e-9 else i)
    return slots


def offline_waypoints(exported: TinyExport, frames: list[DriveFrame], which: list[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``ResWorld.forward`` on the k + 1 frames each of ``which`` gets -> cumulative (prior, final), (3, 6, 2)."""
    import torch

    from resworld.geometry import can_bus_matrix, can_bus_row

    T = exported.cfg.num_frames
    picks = [choose_slots(frames, i, T) for i in which]

    def stack(attr: str, dtype) -> torch.Tensor:
        return torch.from_numpy(np.stack([np.stack([getattr(frames[k], attr) for k in p]) for p in picks]).astype(dtype))

    can = np.stack([can_bus_matrix(np.stack([can_bus_row(frames[k].pose, frames[k].ego_status) for k in p])) for p in picks])
    with torch.no_grad():
        out = exported.model(
            images=stack("images", np.uint8),
            intrinsics=stack("intrinsics", np.float32),
            cam_to_ego=stack("cam_to_ego", np.float32),
            post_rot=stack("post_rot", np.float32),
            post_tran=stack("post_tran", np.float32),
            ego_to_global=stack("pose", np.float64),
            can_bus=torch.from_numpy(can.astype(np.float32)),
            command=torch.tensor([frames[i].command for i in which], dtype=torch.int64),
        )
    prior = np.cumsum(out.prior_trajectory.numpy().astype(np.float64), axis=-2)
    final = np.cumsum(out.final_trajectory.numpy().astype(np.float64), axis=-2)
    return {i: (prior[b], final[b]) for b, i in enumerate(which)}


# --------------------------------------------------------------------------- apps and servers


def make_settings(model_dir: Path, **overrides: Any):
    from service.settings import Settings

    base = dict(model_dir=model_dir, intra_op_threads=2, max_queue_delay_ms=1.0, sweep_interval_s=0.05, decode_threads=2)
    base.update(overrides)
    return Settings(**base)


def wait_ready(client, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.02)
    raise TimeoutError("service did not turn ready")


@pytest.fixture
def client_factory():
    """``make(model_dir, **settings)`` -> a started TestClient (ready); all closed at teardown."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    opened = []

    def make(model_dir: Path, ready: bool = True, clock: Any = None, **overrides: Any):
        settings = make_settings(model_dir, **overrides)
        client = TestClient(create_app(settings) if clock is None else create_app(settings, clock=clock))
        client.__enter__()
        opened.append(client)
        if ready:
            wait_ready(client)
        return client

    yield make
    for client in reversed(opened):
        client.__exit__(None, None, None)


class FakeClock:
    """Monotonic seconds that move only when a test says so."""

    def __init__(self, now: float = 1000.0):
        self.now = now

    def __call__(self) -> float:
        return self.now


def metric(client, name: str, **labels: str) -> float | None:
    """One sample of ``GET /metrics`` (None when absent)."""
    from prometheus_client.parser import text_string_to_metric_families

    for family in text_string_to_metric_families(client.get("/metrics").text):
        for sample in family.samples:
            if sample.name == name and all(sample.labels.get(k) == v for k, v in labels.items()):
                return sample.value
    return None


# what ``resworld_fleet.process.ServerProcess`` gets from these tests: two onnxruntime threads (two cores here)
SERVER_SETTINGS = {"RESWORLD_INTRA_OP_THREADS": "2"}


# --------------------------------------------------------------------------- streams with their offline answers


def twelve_hz(n: int, seed: int = 1) -> list[float]:
    """A 12 Hz clock with +-10 ms jitter: history must be picked by time, not by count."""
    jitter = np.random.default_rng(seed).uniform(-0.01, 0.01, n)
    return [round(i / 12 + float(j), 6) for i, j in zip(range(n), jitter)]


# stream name -> (timestamps, the frames compared against the offline model)
STREAMS = {
    "2hz": ([0.0, 0.5, 1.0, 1.5], [0, 1, 2, 3]),
    "12hz": (twelve_hz(14), [0, 5, 6, 9, 12, 13]),
}


@dataclass
class Reference:
    frames: list[DriveFrame]
    compare: list[int]
    offline: dict[int, tuple[np.ndarray, np.ndarray]]  # frame index -> cumulative (prior, final), (3, 6, 2)
    slots: dict[int, list[int]]  # frame index -> frame indices the offline model used, [t, t-1, ...]


_REFERENCES: dict[str, dict[str, Reference]] = {}


def references_for(exported: TinyExport) -> dict[str, Reference]:
    """The streams of ``STREAMS`` with the offline answers of ``exported`` (computed once per mode)."""
    if exported.mode not in _REFERENCES:
        out = {}
        for seed, (name, (times, compare)) in enumerate(STREAMS.items()):
            frames = drive(exported.cfg, times, seed=seed)
            offline = offline_waypoints(exported, frames, compare)
            slots = {i: choose_slots(frames, i, exported.cfg.num_frames) for i in compare}
            out[name] = Reference(frames, compare, offline, slots)
        _REFERENCES[exported.mode] = out
    return _REFERENCES[exported.mode]


@pytest.fixture(scope="session")
def references(any_model) -> dict[str, Reference]:
    return references_for(any_model)


@pytest.fixture(scope="session")
def warp_references(warp_model) -> dict[str, Reference]:
    return references_for(warp_model)


def assert_matches_offline(result: dict[str, Any], ref: Reference, i: int, atol: float = 1e-4) -> None:
    """One service result against the offline model: waypoints, every mode, and the history used."""
    from service.schemas import COMMANDS

    prior, final = ref.offline[i]
    f = ref.frames[i]
    cmd = f.command
    assert result["command"] == COMMANDS[cmd]
    np.testing.assert_allclose(result["prior_waypoints"], prior[cmd], atol=atol, rtol=0)
    np.testing.assert_allclose(result["final_waypoints"], final[cmd], atol=atol, rtol=0)
    if result.get("modes"):
        for m, name in enumerate(COMMANDS):
            np.testing.assert_allclose(result["modes"][name]["final_waypoints"], final[m], atol=atol, rtol=0)
            np.testing.assert_allclose(result["modes"][name]["prior_waypoints"], prior[m], atol=atol, rtol=0)
    used = [slot["timestamp"] for slot in result["history"]["frames"]]
    assert used == [ref.frames[k].timestamp for k in ref.slots[i]]
    assert [slot["stand_in"] for slot in result["history"]["frames"][1:]] == [k == i for k in ref.slots[i][1:]]


@pytest.fixture(scope="module")
def programs() -> None:
    """The fleet's programs (Debian's nginx and redis-server): missing, the test fails rather than skips."""
    from resworld_fleet.router import MissingProgram, find_program

    for name in ("nginx", "redis-server"):
        try:
            find_program(name, name)
        except MissingProgram as exc:
            pytest.fail(str(exc))


def fleet_process(model_dir: Path, state_file: Path, port: int, replicas: int = 2):
    """``resworld fleet`` of ``replicas`` one-thread replicas as its own process, output piped; TERM if the
    test process dies (the fleet then stops its children as on any SIGTERM)."""
    import os
    import signal
    import subprocess
    import sys

    from resworld_fleet.process import ROOT, die_with_parent

    env = dict(os.environ, PYTHONPATH=str(ROOT), RESWORLD_INTRA_OP_THREADS="1", RESWORLD_DECODE_THREADS="1")
    cmd = [sys.executable, "-m", "resworld_cli", "fleet", "--model-dir", str(model_dir),
           "--replicas", str(replicas), "--port", str(port), "--state-file", str(state_file)]  # fmt: skip
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=die_with_parent(signal.SIGTERM))  # fmt: skip
