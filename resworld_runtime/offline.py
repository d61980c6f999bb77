"""The offline plan through the three graphs, numpy only.

Feeds k + 1 frames through ``image_stage``, ``bev_stage`` and ``head`` exactly as
:meth:`model.network.ResWorld.forward` composes its stages, with the per-frame
transforms computed by ``resworld/geometry.py`` (float64) as the service does.
The exporter uses it for its end-to-end parity check, the tests for the
offline-equals-stages invariant; it is also the reference for the service's
stateful path (which caches the same per-frame results).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from resworld import geometry

RunGraph = Callable[..., dict[str, np.ndarray]]  # run(graph_name, **feeds) -> outputs
# the model inputs of one batch, by name: plan_offline's arguments and ResWorld.forward's;
# every dataset sample carries these keys (frames [t, t-1, ...])
INPUT_KEYS = ("images", "intrinsics", "cam_to_ego", "post_rot", "post_tran", "ego_to_global", "can_bus", "command")


def frame_geometry(config: dict[str, Any], ego_to_global: np.ndarray, cam_to_ego: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame transforms for one sample, frames [t, t-1, ...].

    ego_to_global (T, 4, 4), cam_to_ego (T, N, 4, 4) -> ``cam_to_target`` (T, N, 4, 4)
    (current ego in ``project`` mode, the frame's own ego in ``warp`` mode),
    ``frame_to_current`` (T, 4, 4) and the depth net's ``camera_vector_cam_to_ego``
    (the current frame's extrinsics for every frame when ``camera_vector == "key"``),
    all float32.
    """
    flags = config["flags"]
    poses = np.asarray(ego_to_global, dtype=np.float64)
    cams = np.asarray(cam_to_ego, dtype=np.float64)
    if flags["temporal_mode"] == "project":
        target = np.stack([geometry.cameras_to_current(poses[0], poses[f], cams[f]) for f in range(len(poses))])
    else:
        target = cams
    vec = np.broadcast_to(cams[:1], cams.shape) if flags["camera_vector"] == "key" else cams
    return {
        "cam_to_target": target.astype(np.float32),
        "frame_to_current": geometry.relative_pose(poses[0], poses).astype(np.float32),
        "camera_vector_cam_to_ego": np.ascontiguousarray(vec, dtype=np.float32),
    }


def plan_offline(
    run: RunGraph,
    config: dict[str, Any],
    images: np.ndarray,  # (B, T, N, H, W, 3) uint8
    intrinsics: np.ndarray,  # (B, T, N, 3, 3)
    cam_to_ego: np.ndarray,  # (B, T, N, 4, 4)
    post_rot: np.ndarray,  # (B, T, N, 3, 3)
    post_tran: np.ndarray,  # (B, T, N, 3)
    ego_to_global: np.ndarray,  # (B, T, 4, 4) float64
    can_bus: np.ndarray,  # (B, T, 18)
    command: np.ndarray,  # (B,) int64
) -> dict[str, np.ndarray]:
    """All k + 1 frames through the three graphs -> the head's outputs by name."""
    b, t = images.shape[:2]
    geo = [frame_geometry(config, ego_to_global[i], cam_to_ego[i]) for i in range(b)]

    def stacked(key: str) -> np.ndarray:
        return np.stack([g[key] for g in geo])

    def flat(x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(x.reshape(b * t, *x.shape[2:]))

    f32 = {"intrinsics": intrinsics, "post_rot": post_rot, "post_tran": post_tran}
    f32 = {k: flat(np.asarray(v, dtype=np.float32)) for k, v in f32.items()}
    frustum = run(
        "image_stage", images=flat(images), cam_to_ego=flat(stacked("camera_vector_cam_to_ego")), **f32
    )["frustum"]
    bev = run("bev_stage", frustum=frustum, cam_to_target=flat(stacked("cam_to_target")), **f32)["bev"]
    feeds = {
        "bev": bev.reshape(b, t, *bev.shape[1:]),
        "can_bus": np.asarray(can_bus, dtype=np.float32),
        "command": np.asarray(command, dtype=np.int64),
    }
    if config["flags"]["temporal_mode"] == "warp":
        feeds["frame_to_current"] = stacked("frame_to_current")
    return run("head", **feeds)
