"""nuScenes replay: build request frames from a nuScenes tree's JSON tables, stream a
scene to the service, score the plans against the logged drive (``resworld replay-nuscenes``).

Reads the tables directly (no nuscenes-devkit). ``samples.released_samples`` builds the
same inputs offline for ``resworld eval --nuscenes``. See ``docs/clients.md``.
"""

from .replay import (
    FrameScore,
    KeyframeInputs,
    ReplayFrame,
    ReplayResult,
    future_offsets,
    keyframe_inputs,
    l2_by_horizon,
    lidar_command,
    replay,
    resize_crop,
    scene_frames,
)
from .samples import released_samples
from .tables import NuScenesFormatError, NuScenesTables, can_bus_ego_status, load_can_bus_pose, quaternion_matrix, transform

__all__ = [
    "FrameScore",
    "KeyframeInputs",
    "NuScenesFormatError",
    "NuScenesTables",
    "ReplayFrame",
    "ReplayResult",
    "can_bus_ego_status",
    "future_offsets",
    "keyframe_inputs",
    "l2_by_horizon",
    "lidar_command",
    "load_can_bus_pose",
    "quaternion_matrix",
    "released_samples",
    "replay",
    "resize_crop",
    "scene_frames",
    "transform",
]
