"""nuScenes replay: stream a nuScenes scene to the service and score the plans against
the logged drive (``resworld replay-nuscenes``). The frames' inputs come from
``resworld_data.nuscenes``. See ``docs/clients.md``.
"""

from .nuscenes import FrameScore, ReplayFrame, ReplayResult, l2_by_horizon, replay, scene_frames

__all__ = ["FrameScore", "ReplayFrame", "ReplayResult", "l2_by_horizon", "replay", "scene_frames"]
