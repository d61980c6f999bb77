"""nuScenes replay: build request frames from a nuScenes tree's JSON tables, stream a
scene to the service, score the plans against the logged drive (``resworld replay-nuscenes``).

Reads the tables directly (no nuscenes-devkit). See ``docs/clients.md``.
"""

from .replay import FrameScore, ReplayFrame, ReplayResult, future_offsets, l2_by_horizon, replay, resize_crop, scene_frames
from .tables import NuScenesFormatError, NuScenesTables, can_bus_ego_status, load_can_bus_pose, quaternion_matrix, transform

__all__ = [
    "FrameScore",
    "NuScenesFormatError",
    "NuScenesTables",
    "ReplayFrame",
    "ReplayResult",
    "can_bus_ego_status",
    "future_offsets",
    "l2_by_horizon",
    "load_can_bus_pose",
    "quaternion_matrix",
    "replay",
    "resize_crop",
    "scene_frames",
    "transform",
]
