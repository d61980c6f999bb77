"""nuScenes tables and keyframe inputs, read from a nuScenes tree's JSON tables
directly (no nuscenes-devkit); numpy only. ``keyframe_inputs`` builds one sample's
request inputs as the released test pipeline does; ``released_samples`` the same
inputs offline for ``resworld eval --nuscenes``. The service replay is
``clients.replay``. See ``docs/clients.md``.
"""

from .keyframes import KeyframeInputs, future_offsets, keyframe_inputs, lidar_command, resize_crop
from .samples import released_samples
from .tables import NuScenesFormatError, NuScenesTables, can_bus_ego_status, load_can_bus_pose, quaternion_matrix, transform

__all__ = [
    "KeyframeInputs",
    "NuScenesFormatError",
    "NuScenesTables",
    "can_bus_ego_status",
    "future_offsets",
    "keyframe_inputs",
    "lidar_command",
    "load_can_bus_pose",
    "quaternion_matrix",
    "released_samples",
    "resize_crop",
    "transform",
]
