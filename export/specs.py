"""Declarative description of the three ONNX graphs (optimum-exporter style).

One :class:`GraphExportSpec` per stage: input names, dtypes and shapes with the
dynamic batch axis (``"batch"``), output names, a tolerance per output, and a
generator of realistic dummy inputs (rigid camera rigs, plausible intrinsics and
image-augmentation matrices, uint8 images, distinct ego poses for the history
frames). The names and shapes are the stage I/O contract of
``docs/architecture.md``; the generic exporter (``export/exporter.py``) and the
validator read nothing else.

numpy only: the dummy inputs are also what the tests feed to onnxruntime.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from resworld import geometry

BATCH = "batch"  # symbolic name of the dynamic batch axis in every graph and the manifest

Shape = tuple[int | str, ...]


@dataclass(frozen=True)
class GraphInput:
    """One input of an ONNX stage graph (``service.validation.InputSpec`` is what a client frame must look like)."""

    name: str
    dtype: str  # numpy dtype name
    shape: Shape  # BATCH marks the dynamic axis


@dataclass(frozen=True)
class GraphOutput:
    """One graph output and the parity it must keep against PyTorch.

    Passes when ``max|onnx - torch| <= atol + rtol * max|torch|`` (per output,
    over the whole tensor): ``rtol`` scales with the output's magnitude so that a
    trained checkpoint with larger activations is judged like a random one.
    """

    name: str
    dtype: str
    shape: Shape
    atol: float
    rtol: float = 0.0

    def tolerance(self, reference_scale: float) -> float:
        return self.atol + self.rtol * reference_scale


@dataclass(frozen=True)
class GraphExportSpec:
    """Everything the generic exporter needs to know about one graph."""

    name: str
    inputs: tuple[GraphInput, ...]
    outputs: tuple[GraphOutput, ...]
    make_inputs: Callable[[int, np.random.Generator], dict[str, np.ndarray]]

    @property
    def input_names(self) -> list[str]:
        return [i.name for i in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [o.name for o in self.outputs]

    def concrete_shape(self, shape: Shape, batch: int) -> tuple[int, ...]:
        return tuple(batch if d == BATCH else int(d) for d in shape)


# ---------------------------------------------------------------- dummy inputs

# OpenCV camera axes (x right, y down, z forward) in ego axes (x forward, y left, z up)
_CAM_AXES_IN_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# nuScenes-like rig: yaw of each camera in the official order, mount position (m)
_RIG_YAW_DEG = (55.0, 0.0, -55.0, 110.0, 180.0, -110.0)
_RAW_SIZE = (900, 1600)  # (H, W) of the raw camera images the intrinsics refer to


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry)
    mx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    my = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return _rot_z(rz) @ my @ mx


def camera_rig(cfg: Any, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One frame's calibration for ``cfg.image.num_cams`` cameras, float64.

    Intrinsics of a 1600 x 900 camera (f ~ 1260 px), cameras looking out around the
    car at ~1.6 m with a small random mounting error, and the resize + bottom-crop
    image augmentation (``post_rot``/``post_tran``) that maps the raw image onto the
    network's input size.
    """
    n, (h, w) = cfg.image.num_cams, (cfg.image.height, cfg.image.width)
    raw_h, raw_w = _RAW_SIZE
    intr = np.zeros((n, 3, 3))
    cam_to_ego = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        f = 1260.0 * (1.0 + 0.02 * rng.standard_normal())
        intr[i] = [[f, 0.0, raw_w / 2 + rng.normal(0, 5)], [0.0, f, raw_h / 2 + rng.normal(0, 5)], [0.0, 0.0, 1.0]]
        yaw = np.radians(_RIG_YAW_DEG[i % len(_RIG_YAW_DEG)] + (360.0 / n) * (i // len(_RIG_YAW_DEG)))
        mount = _rot_xyz(*rng.normal(0.0, 0.01, 3))
        cam_to_ego[i, :3, :3] = _rot_z(yaw) @ mount @ _CAM_AXES_IN_EGO
        cam_to_ego[i, :3, 3] = [1.0 * np.cos(yaw) + 0.5, 0.9 * np.sin(yaw), 1.6 + rng.normal(0, 0.02)]
    scale = w / raw_w * (1.0 + rng.uniform(0.0, 0.04))
    crop_x = (raw_w * scale - w) / 2
    crop_y = raw_h * scale - h  # keep the bottom (the road), as BEVDet's test-time crop
    post_rot = np.tile(np.diag([scale, scale, 1.0]), (n, 1, 1))
    post_tran = np.tile([-crop_x, -crop_y, 0.0], (n, 1))
    return {"intrinsics": intr, "cam_to_ego": cam_to_ego, "post_rot": post_rot, "post_tran": post_tran}


def ego_poses(num_frames: int, rng: np.random.Generator, spacing_s: float = 0.5) -> np.ndarray:
    """Ego-to-global poses (T, 4, 4) float64 in order [t, t-1, ...]: a car driving a curve."""
    speed = rng.uniform(3.0, 12.0)
    yaw_rate = rng.uniform(-0.3, 0.3)
    yaw0 = rng.uniform(0.0, 2 * np.pi)
    origin = rng.uniform(-500.0, 500.0, 2)
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    for f in range(num_frames):
        t = -f * spacing_s
        yaw = yaw0 + yaw_rate * t
        poses[f, :3, :3] = _rot_xyz(rng.normal(0, 0.005), rng.normal(0, 0.005), yaw)
        poses[f, :2, 3] = origin + speed * t * np.array([np.cos(yaw0), np.sin(yaw0)])
        poses[f, 2, 3] = rng.normal(0.0, 0.05)
    return poses


def _images(cfg: Any, batch: int, rng: np.random.Generator) -> np.ndarray:
    ic = cfg.image
    # smooth-ish content rather than white noise: coarse blocks plus noise
    coarse = rng.integers(0, 256, (batch, ic.num_cams, ic.height // 8 + 1, ic.width // 8 + 1, 3))
    up = coarse.repeat(8, axis=2).repeat(8, axis=3)[:, :, : ic.height, : ic.width]
    noisy = up + rng.integers(-20, 21, up.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def _rigs(cfg: Any, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    rigs = [camera_rig(cfg, rng) for _ in range(batch)]
    return {k: np.stack([r[k] for r in rigs]).astype(np.float32) for k in rigs[0]}


def _frustum(cfg: Any, batch: int, rng: np.random.Generator) -> np.ndarray:
    """Depth-probability x context, collapsed over image rows, as the image stage makes it."""
    ic = cfg.image
    hf, wf = ic.feature_size
    m = batch * ic.num_cams
    logits = rng.normal(0.0, 2.0, (m, ic.depth_bins, hf, wf))
    depth = np.exp(logits - logits.max(1, keepdims=True))
    depth /= depth.sum(1, keepdims=True)
    context = rng.normal(0.0, 1.0, (m, ic.context_channels, hf, wf))
    frustum = np.einsum("mkhw,mchw->mckw", depth, context)
    return frustum.reshape(batch, ic.num_cams, ic.context_channels, ic.depth_bins, wf).astype(np.float32)


def image_inputs(cfg: Any, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    rig = _rigs(cfg, batch, rng)
    return {"images": _images(cfg, batch, rng), **rig}


def bev_inputs(cfg: Any, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A history frame's frustum and its cameras in the current ego frame (project-mode use)."""
    rig = _rigs(cfg, batch, rng)
    targets = []
    for b in range(batch):
        poses = ego_poses(cfg.num_frames, rng, cfg.history_spacing_s)
        frame = int(rng.integers(0, cfg.num_frames))
        targets.append(geometry.cameras_to_current(poses[0], poses[frame], rig["cam_to_ego"][b].astype(np.float64)))
    return {
        "frustum": _frustum(cfg, batch, rng),
        "intrinsics": rig["intrinsics"],
        "cam_to_target": np.stack(targets).astype(np.float32),
        "post_rot": rig["post_rot"],
        "post_tran": rig["post_tran"],
    }


def head_inputs(cfg: Any, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """k + 1 BEV embeddings, CAN-bus rows from real poses, a command; warp: frame_to_current."""
    t, e = cfg.num_frames, cfg.bev.embed_dims
    hb, wb = cfg.bev.head_size
    can_bus, frame_to_current = [], []
    rotation = getattr(cfg, "can_bus_rotation", geometry.LEGACY_CAN_BUS_ROTATION)
    for _ in range(batch):
        poses = ego_poses(t, rng, cfg.history_spacing_s)
        status = rng.normal(0.0, 1.0, (t, geometry.EGO_STATUS_DIMS))
        rows = np.stack([geometry.can_bus_row(p, s, rotation) for p, s in zip(poses, status)])
        can_bus.append(geometry.can_bus_matrix(rows, wrap_yaw=getattr(cfg, "can_bus_wrap_yaw", True)))
        frame_to_current.append(geometry.relative_pose(poses[0], poses))
    feeds = {
        "bev": rng.normal(0.0, 1.0, (batch, t, e, hb, wb)).astype(np.float32),
        "can_bus": np.stack(can_bus).astype(np.float32),
        "command": rng.integers(0, cfg.head.num_modes, batch).astype(np.int64),
    }
    if cfg.flags.temporal_mode == "warp":
        feeds["frame_to_current"] = np.stack(frame_to_current).astype(np.float32)
    return feeds


# ---------------------------------------------------------------- the graphs

# Tolerances (max abs error over the tensor, see GraphOutput). Trajectories: the
# service invariant (1e-4 m). frustum and bev are float32 conv stacks whose error
# grows with depth and magnitude; measured on tiny and official (docs/export.md)
# they sit two orders of magnitude below these bounds.
TRAJECTORY_ATOL = 1e-4
FRUSTUM_ATOL, FRUSTUM_RTOL = 1e-4, 1e-4
BEV_ATOL, BEV_RTOL = 1e-4, 1e-4
BEV_FUTURE_ATOL, BEV_FUTURE_RTOL = 1e-4, 1e-4


def image_stage_spec(cfg: Any) -> GraphExportSpec:
    ic = cfg.image
    n, h, w = ic.num_cams, ic.height, ic.width
    _, wf = ic.feature_size
    return GraphExportSpec(
        name="image_stage",
        inputs=(
            GraphInput("images", "uint8", (BATCH, n, h, w, 3)),
            GraphInput("intrinsics", "float32", (BATCH, n, 3, 3)),
            GraphInput("cam_to_ego", "float32", (BATCH, n, 4, 4)),
            GraphInput("post_rot", "float32", (BATCH, n, 3, 3)),
            GraphInput("post_tran", "float32", (BATCH, n, 3)),
        ),
        outputs=(
            GraphOutput("frustum", "float32", (BATCH, n, ic.context_channels, ic.depth_bins, wf), FRUSTUM_ATOL, FRUSTUM_RTOL),
        ),
        make_inputs=lambda batch, rng: image_inputs(cfg, batch, rng),
    )


def bev_stage_spec(cfg: Any) -> GraphExportSpec:
    ic = cfg.image
    n = ic.num_cams
    _, wf = ic.feature_size
    hb, wb = cfg.bev.head_size
    return GraphExportSpec(
        name="bev_stage",
        inputs=(
            GraphInput("frustum", "float32", (BATCH, n, ic.context_channels, ic.depth_bins, wf)),
            GraphInput("intrinsics", "float32", (BATCH, n, 3, 3)),
            GraphInput("cam_to_target", "float32", (BATCH, n, 4, 4)),
            GraphInput("post_rot", "float32", (BATCH, n, 3, 3)),
            GraphInput("post_tran", "float32", (BATCH, n, 3)),
        ),
        outputs=(GraphOutput("bev", "float32", (BATCH, cfg.bev.embed_dims, hb, wb), BEV_ATOL, BEV_RTOL),),
        make_inputs=lambda batch, rng: bev_inputs(cfg, batch, rng),
    )


def head_spec(cfg: Any, with_bev_future: bool = False) -> GraphExportSpec:
    t, e = cfg.num_frames, cfg.bev.embed_dims
    hb, wb = cfg.bev.head_size
    hc = cfg.head
    inputs = [
        GraphInput("bev", "float32", (BATCH, t, e, hb, wb)),
        GraphInput("can_bus", "float32", (BATCH, t, hc.can_bus_dims)),
        GraphInput("command", "int64", (BATCH,)),
    ]
    if cfg.flags.temporal_mode == "warp":
        inputs.append(GraphInput("frame_to_current", "float32", (BATCH, t, 4, 4)))
    traj = (BATCH, hc.num_modes, hc.fut_steps, 2)
    outputs = [
        GraphOutput("prior_trajectory", "float32", traj, TRAJECTORY_ATOL),
        GraphOutput("final_trajectory", "float32", traj, TRAJECTORY_ATOL),
    ]
    if with_bev_future:
        outputs.append(GraphOutput("bev_future", "float32", (BATCH, e, hb, wb), BEV_FUTURE_ATOL, BEV_FUTURE_RTOL))
    return GraphExportSpec(
        name="head",
        inputs=tuple(inputs),
        outputs=tuple(outputs),
        make_inputs=lambda batch, rng: head_inputs(cfg, batch, rng),
    )


def graph_specs(cfg: Any, with_bev_future: bool = False) -> dict[str, GraphExportSpec]:
    """The three graphs in ``resworld_runtime.manifest.GRAPH_NAMES`` order."""
    return {
        "image_stage": image_stage_spec(cfg),
        "bev_stage": bev_stage_spec(cfg),
        "head": head_spec(cfg, with_bev_future),
    }


def offline_inputs(cfg: Any, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """k + 1 realistic frames per sample for :func:`plan_offline` and ``ResWorld.forward``.

    One camera rig per sample (a fixed rig, as on a car), a distinct ego pose per
    frame, fresh images per frame, CAN-bus rows built from the poses in the config's
    conventions (``can_bus_rotation``, ``can_bus_wrap_yaw``).
    """
    t = cfg.num_frames
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("images", "intrinsics", "cam_to_ego", "post_rot", "post_tran")}
    poses, can_bus = [], []
    rotation = getattr(cfg, "can_bus_rotation", geometry.LEGACY_CAN_BUS_ROTATION)
    for _ in range(batch):
        rig = camera_rig(cfg, rng)
        for key in ("intrinsics", "cam_to_ego", "post_rot", "post_tran"):
            out[key].append(np.broadcast_to(rig[key], (t, *rig[key].shape)).astype(np.float32))
        out["images"].append(image_inputs(cfg, t, rng)["images"])
        frame_poses = ego_poses(t, rng, cfg.history_spacing_s)
        status = rng.normal(0.0, 1.0, (t, geometry.EGO_STATUS_DIMS))
        rows = np.stack([geometry.can_bus_row(p, s, rotation) for p, s in zip(frame_poses, status)])
        poses.append(frame_poses)
        can_bus.append(geometry.can_bus_matrix(rows, wrap_yaw=getattr(cfg, "can_bus_wrap_yaw", True)))
    inputs = {k: np.stack(v) for k, v in out.items()}
    inputs["ego_to_global"] = np.stack(poses)  # float64
    inputs["can_bus"] = np.stack(can_bus).astype(np.float32)
    inputs["command"] = rng.integers(0, cfg.head.num_modes, batch).astype(np.int64)
    return inputs
