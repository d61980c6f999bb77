"""Typed configuration of the synthetic driving world, its camera rig and renderer.

Every knob that changes what a seed produces lives here, in frozen dataclasses, so
that a dataset's ``index.json`` can record the exact configuration it was made with.
Units are in the field names or comments; frames follow ``resworld.geometry``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

# Simulation clock: 12 Hz like the nuScenes camera sweeps; a keyframe every 6 ticks (2 Hz).
TICK_RATE_HZ = 12
TICKS_PER_KEYFRAME = 6
KEYFRAME_INTERVAL_S = TICKS_PER_KEYFRAME / TICK_RATE_HZ  # 0.5 s

# Planning horizon of the model: 6 waypoints, 0.5 s apart.
FUTURE_STEPS = 6

Rate = Literal["keyframe", "12hz"]
RATES: tuple[str, ...] = ("keyframe", "12hz")


def ticks_per_frame(rate: str) -> int:
    """Simulation ticks between two frames of a stream at ``rate``."""
    if rate == "keyframe":
        return TICKS_PER_KEYFRAME
    if rate == "12hz":
        return 1
    raise ValueError(f"rate must be one of {RATES}, got {rate!r}")


@dataclass(frozen=True)
class EventConfig:
    """Scenario events that make the ego's future depend on how others move (opt-in).

    All rates are 0 by default: a ``WorldConfig()`` has no events and produces the
    world it always did. ``EventConfig.dynamic()`` is the preset of
    ``WorldConfig.dynamic()`` (``resworld synth --world dynamic``). Events are placed
    along the ego's route for the first ``horizon_s`` seconds of the scene, each from
    a random stream of its own under the scene's seed (``events.py``).
    """

    crosswalk_p: float = 0.0  # share of the crosswalks on the ego's route where a pedestrian crosses
    jaywalk_per_km: float = 0.0  # pedestrians crossing mid-block, per km of the ego's route
    pull_out_per_km: float = 0.0  # vehicles leaving the parking shoulder ahead of the ego, per km of route
    cut_in_per_min: float = 0.0  # vehicles changing from the next lane in front of the ego, per minute
    hard_brake_per_min: float = 0.0  # the ego's leader brakes hard, per minute of following a moving leader

    crossing_speed_mps: tuple[float, float] = (1.1, 1.7)  # walking speed of a crossing pedestrian
    # the pedestrian steps into the ego's lane this long before the ego, at its speed then, would get there
    crossing_lead_s: tuple[float, float] = (-0.5, 1.5)
    far_side_fraction: float = 0.3  # crossings that start from the far curb (opposite lanes first)
    pull_out_lead_s: tuple[float, float] = (1.5, 3.5)  # ego's time to the parked vehicle when it starts
    pull_out_duration_s: tuple[float, float] = (2.5, 4.0)  # shoulder to lane centre
    cut_in_gap_m: tuple[float, float] = (3.0, 12.0)  # bumper gap ahead of the ego when the lane change starts
    cut_in_duration_s: tuple[float, float] = (1.5, 3.0)  # next lane centre to the ego's lane centre
    cut_in_slower_mps: tuple[float, float] = (0.5, 2.0)  # how much slower than the ego's desired speed it drives
    hard_brake_decel_mps2: tuple[float, float] = (4.5, 7.0)
    hard_brake_duration_s: tuple[float, float] = (1.0, 2.2)
    horizon_s: float = 30.0  # events are placed for this much of the scene (any length: the same events)

    @property
    def enabled(self) -> bool:
        return any(r > 0 for r in (self.crosswalk_p, self.jaywalk_per_km, self.pull_out_per_km,
                                   self.cut_in_per_min, self.hard_brake_per_min))

    @classmethod
    def dynamic(cls) -> "EventConfig":
        """The event rates of ``WorldConfig.dynamic()``."""
        return cls(crosswalk_p=0.3, jaywalk_per_km=15.0, pull_out_per_km=50.0, cut_in_per_min=4.0,
                   hard_brake_per_min=30.0)


@dataclass(frozen=True)
class WorldConfig:
    """Road network, traffic and scene population.

    The road network is a jittered grid of signalised intersections joined by roads
    with two lanes each way (right-hand traffic), a parking shoulder and sidewalks.
    """

    grid_size: tuple[int, int] = (4, 4)  # intersections along global x, y
    block_length_m: tuple[float, float] = (75.0, 110.0)  # node spacing, uniform range
    node_jitter_m: float = 5.0  # cross-road offset of each node, makes S-bends
    max_bow_m: float = 7.0  # sideways bulge of a curved road segment
    curved_fraction: float = 0.6  # share of road segments that bow
    lane_width_m: float = 3.5  # two lanes each way
    shoulder_width_m: float = 2.5  # parking strip between edge line and curb
    sidewalk_width_m: float = 3.0
    map_resolution_m: float = 0.1  # drivable-area / surface raster cell size
    map_margin_m: float = 55.0  # raster border around the outermost nodes

    num_vehicles: int = 40  # moving vehicles besides the ego
    num_parked: int = 30
    num_pedestrians: int = 40
    building_fill: float = 0.85  # probability that a building slot is built on

    vehicle_speed_mps: tuple[float, float] = (8.0, 14.0)  # desired speed range
    ego_speed_mps: tuple[float, float] = (7.0, 12.0)
    pedestrian_speed_mps: tuple[float, float] = (0.9, 1.6)
    standing_pedestrian_fraction: float = 0.25

    green_s: tuple[float, float] = (8.0, 14.0)  # green time per direction pair
    clearance_s: float = 3.0  # all-red time between the two phases
    warmup_s: float = 6.0  # traffic runs this long before the scene starts

    events: EventConfig = field(default_factory=EventConfig)  # none by default

    def __post_init__(self) -> None:
        if isinstance(self.events, dict):  # as ``index.json`` stores it
            fields = {k: tuple(v) if isinstance(v, list) else v for k, v in self.events.items()}
            object.__setattr__(self, "events", EventConfig(**fields))

    @classmethod
    def dynamic(cls, **overrides: object) -> "WorldConfig":
        """The default world with every scenario event on (``EventConfig.dynamic()``)."""
        return cls(**{"events": EventConfig.dynamic(), **overrides})  # type: ignore[arg-type]


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the rig, mounted on the ego.

    ``yaw_deg`` turns the optical axis about ego z (0 = forward, positive = left);
    ``pitch_deg`` tilts it down. ``hfov_deg`` is the horizontal field of view of the
    nominal 1600 x 900 nuScenes image that the intrinsics are derived from.
    """

    name: str
    translation_m: tuple[float, float, float]  # ego frame, x forward, y left, z up
    yaw_deg: float
    hfov_deg: float = 70.0
    pitch_deg: float = 0.0


# Positions and yaws approximate the nuScenes calibration; FOVs follow the sensor spec
# (70 deg, 110 deg for the back camera). Order = the model's camera order.
NUSCENES_RIG: tuple[CameraSpec, ...] = (
    CameraSpec("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 55.0),
    CameraSpec("CAM_FRONT", (1.70, 0.02, 1.51), 0.0),
    CameraSpec("CAM_FRONT_RIGHT", (1.52, -0.49, 1.51), -55.0),
    CameraSpec("CAM_BACK_LEFT", (1.04, 0.71, 1.56), 110.0),
    CameraSpec("CAM_BACK", (0.03, 0.00, 1.57), 180.0, hfov_deg=110.0),
    CameraSpec("CAM_BACK_RIGHT", (1.04, -0.71, 1.56), -110.0),
)


@dataclass(frozen=True)
class RenderConfig:
    """Image size and ray-casting limits.

    Images are rendered directly at network size: the intrinsics are the nuScenes-like
    1600 x 900 ones scaled by ``width / 1600`` with the bottom ``height`` rows kept (the
    released test pipeline's resize + crop), so post_rot = I and post_tran = 0.
    """

    height: int = 96
    width: int = 256
    cameras: tuple[CameraSpec, ...] = field(default=NUSCENES_RIG)
    max_ground_distance_m: float = 1000.0  # farther ground hits count as sky
    max_box_distance_m: float = 160.0  # boxes whose centre is farther are not drawn
    fog_distance_m: float = 300.0  # colour haze e-folding distance

    def __post_init__(self) -> None:
        if self.height < 2 or self.width < 2:
            raise ValueError(f"image size must be at least 2x2, got {self.height}x{self.width}")


# Named worlds (``resworld synth --world``, the timing and event-report scripts).
WORLD_PRESETS = {"default": WorldConfig, "dynamic": WorldConfig.dynamic}
