"""Synthetic driving world: seeded road network, traffic, 6-camera rig, ray-cast
renderer, ground truth in the planner's conventions, and an on-disk dataset.

numpy only (PIL for the dataset's image files); never imports torch, onnx or fastapi.
See ``docs/synthetic-world.md``.

    scene = Scene.generate(seed=0)
    for frame in scene.frames(rate="keyframe", render=RenderConfig(height=96, width=256)):
        frame.images, frame.gt_future, frame.command, ...
"""

from .camera import CameraRig, cam_to_ego_matrix, nominal_intrinsics, scale_intrinsics
from .config import (
    FUTURE_STEPS,
    KEYFRAME_INTERVAL_S,
    NUSCENES_RIG,
    RATES,
    TICK_RATE_HZ,
    TICKS_PER_KEYFRAME,
    CameraSpec,
    EventConfig,
    RenderConfig,
    WorldConfig,
    ticks_per_frame,
)
from .dataset import DatasetFormatError, Sample, SynthDataset, write_dataset
from .population import AGENT_CLASS_NAMES, AGENT_PEDESTRIAN, AGENT_VEHICLE, Boxes
from .render import Renderer
from .roads import SURFACE_NAMES, RoadMap
from .scene import EGO_CENTRE_AHEAD_M, EGO_SIZE_M, Frame, Scene

__all__ = [
    "AGENT_CLASS_NAMES",
    "AGENT_PEDESTRIAN",
    "AGENT_VEHICLE",
    "Boxes",
    "CameraRig",
    "CameraSpec",
    "DatasetFormatError",
    "EventConfig",
    "EGO_CENTRE_AHEAD_M",
    "EGO_SIZE_M",
    "FUTURE_STEPS",
    "Frame",
    "KEYFRAME_INTERVAL_S",
    "NUSCENES_RIG",
    "RATES",
    "Renderer",
    "RenderConfig",
    "RoadMap",
    "SURFACE_NAMES",
    "Sample",
    "Scene",
    "SynthDataset",
    "TICKS_PER_KEYFRAME",
    "TICK_RATE_HZ",
    "WorldConfig",
    "cam_to_ego_matrix",
    "nominal_intrinsics",
    "scale_intrinsics",
    "ticks_per_frame",
    "write_dataset",
]
