"""The released pipeline's test inputs for a nuScenes scene, offline (no service).

The same per-sample inputs the replay sends (:func:`clients.replay.nuscenes.keyframe_inputs`),
stacked over [t, t-1, t-2] as the released dataset does (reference section 3.1: the
previous keyframes of the scene; the current sample stands in where the scene has
none), with the CAN-bus matrix in the model's conventions (reference section 3.5):

* rows from the LIDAR_TOP keyframe's logged ego pose; ``released`` models get
  [w, w, w, w] with the logged quaternion's sign, ``quaternion`` models the unit
  quaternion (w >= 0);
* translation and yaw differences to the next-older row, the oldest row's zero; the
  yaw difference wrapped or not as the model's ``can_bus_wrap_yaw`` says.

The result feeds :func:`model.evaluate.commanded_plans` (``resworld eval --nuscenes``),
whose plans the service's must equal.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from resworld.geometry import can_bus_matrix, can_bus_row, pose_from_record

from .keyframes import KeyframeInputs, keyframe_inputs
from .tables import NuScenesTables


def can_bus_row_of(k: KeyframeInputs, rotation: str) -> np.ndarray:
    """One sample's absolute CAN-bus row from its logged LIDAR_TOP ego pose."""
    record = k.can_bus_pose
    pose = pose_from_record(record["translation"], record["rotation"])
    return can_bus_row(pose, k.ego_status, rotation, np.asarray(record["rotation"], dtype=np.float64))


def released_samples(
    tables: NuScenesTables,
    scene_name: str,
    config: dict[str, Any],
    can_bus_dir: str | Path | None = None,
    max_frames: int | None = None,
) -> list[dict[str, Any]]:
    """Per sample: the model inputs (``resworld_runtime.offline.INPUT_KEYS``, frames [t, t-1, ...]) plus
    ``gt_future`` (6, 2), ``gt_valid`` (6,), ``sample_token`` and ``command_rule``.

    ``config`` is the model's config dict (a manifest's ``config`` or ``ResWorldConfig.to_dict()``).
    """
    image = config["image"]
    cameras = list(image["camera_order"])[: int(image["num_cams"])]
    rotation = config.get("can_bus_rotation", "quaternion")
    wrap = bool(config.get("can_bus_wrap_yaw", True))
    num_history = int(config["num_frames"]) - 1
    keys = list(keyframe_inputs(tables, scene_name, cameras, (int(image["height"]), int(image["width"])), can_bus_dir, max_frames))
    rows = [can_bus_row_of(k, rotation) for k in keys]
    out = []
    for i, cur in enumerate(keys):
        # released history: the previous keyframes; outside the scene the current sample stands in
        picks = [i] + [i - j if i - j >= 0 else i for j in range(1, num_history + 1)]
        frames = [keys[j] for j in picks]
        out.append({
            "images": np.stack([f.pixels for f in frames]),
            "intrinsics": np.stack([f.intrinsics for f in frames]).astype(np.float32),
            "cam_to_ego": np.stack([f.cam_to_ego for f in frames]).astype(np.float32),
            "post_rot": np.stack([f.post_rot for f in frames]).astype(np.float32),
            "post_tran": np.stack([f.post_tran for f in frames]).astype(np.float32),
            "ego_to_global": np.stack([f.ego_to_global for f in frames]),
            "can_bus": can_bus_matrix(np.stack([rows[j] for j in picks]), wrap_yaw=wrap),
            "command": np.int64(cur.command),
            "gt_future": cur.gt_offsets.astype(np.float32),
            "gt_valid": cur.gt_valid.astype(bool),
            "sample_token": cur.sample_token,
            "command_rule": cur.command_rule,
        })
    return out
