"""The closed loop's contract: what a planner is given at each replanning step and what it returns.

A planner sees what the served model sees (the six cameras rendered from the
*simulated* ego pose, the camera calibration, the ego status and the driving command)
and returns six waypoints, 0.5 s apart, in the planning frame of the ego at plan time
(x right, y forward, metres; ``resworld.geometry``). The reference planner alone also
reads ``PlannerInput.privileged``: the route, the agents, the map, the signals and the
exact ego state, as NAVSIM's PDM-Closed reads the privileged scene.

Frames (``docs/conventions.md``): world = the scene's global frame; ego = x forward,
y left, rear axle origin; planning = x right, y forward, same origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from resworld_data.world import RoadMap

    from .scoring import MapView

PLAN_STEPS = 6  # waypoints per plan
PLAN_INTERVAL_S = 0.5  # seconds between waypoints (the model's keyframe interval)
PLAN_HORIZON_S = PLAN_STEPS * PLAN_INTERVAL_S


@dataclass(frozen=True)
class EgoState:
    """Kinematic-bicycle state of the ego, world frame.

    ``x``, ``y`` are the rear-axle origin (the ego frame's origin, as
    ``Scene.ego_to_global``), metres; ``heading`` radians from the world x-axis;
    ``speed`` m/s along the heading (>= 0: the simulation never reverses);
    ``steering`` front-wheel angle, radians, positive left; ``accel`` the last applied
    longitudinal acceleration, m/s^2; ``yaw_rate`` rad/s (the last step's).
    """

    x: float
    y: float
    heading: float
    speed: float
    steering: float = 0.0
    accel: float = 0.0
    yaw_rate: float = 0.0

    def ego_to_global(self) -> np.ndarray:
        """4x4 ego pose (rear axle on the ground, x forward), as ``Scene.ego_to_global``."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        pose = np.eye(4)
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[:2, 3] = (self.x, self.y)
        return pose

    def ego_status(self) -> np.ndarray:
        """(9,) accel xyz, rotation rate xyz, velocity xyz in ego axes, as ``Scene.ego_status``.

        Lateral acceleration is the centripetal ``speed * yaw_rate``; no gravity, no
        lateral or vertical velocity (a kinematic bicycle does not slip).
        """
        return np.array([self.accel, self.speed * self.yaw_rate, 0.0, 0.0, 0.0, self.yaw_rate,
                         self.speed, 0.0, 0.0])


@dataclass(frozen=True, eq=False)
class PrivilegedView:
    """The scene as the reference planner sees it at one replanning step (world frame).

    ``route`` (M, 2) the route's centreline points every 0.5 m (the path of the ego's
    box centre along lane centres), from the episode start to ``route_length_m`` and on
    along the logged route for a look-ahead past its end, metres; ``route_s`` the ego's
    box centre's arc length along it now; ``agent_boxes``
    (A, 5) ``[x, y, length, width, heading]`` of every agent now (vehicles,
    pedestrians, parked cars, buildings); ``agent_speed`` (A,) m/s; ``agent_kind`` (A,) int8
    (0 vehicle, 1 pedestrian, 2 static object, as ``scoring.AgentTracks``); ``stop_lines``
    (L, 2, 2) end points of each stop line; ``red`` (L,) True where that line's
    signal is red now; ``road_map`` the scene's road network; ``map_view`` the episode's
    map as the scores see it (drivable area, lanes, junctions, route); ``ego`` the
    exact state.
    """

    route: np.ndarray
    route_length_m: float
    route_s: float
    agent_boxes: np.ndarray
    agent_speed: np.ndarray
    agent_kind: np.ndarray
    stop_lines: np.ndarray
    red: np.ndarray
    road_map: "RoadMap"
    map_view: "MapView"
    ego: EgoState


@dataclass(frozen=True, eq=False)
class PlannerInput:
    """One replanning step's input, built from the simulated state (never from the log).

    Shapes: N cameras (rig order), H x W pixels.
    """

    episode_id: str
    step: int  # replanning step index within the episode, 0-based
    timestamp: float  # seconds since the episode start
    camera_names: tuple[str, ...]
    images: np.ndarray  # (N, H, W, 3) uint8 RGB, rendered from the simulated pose
    intrinsics: np.ndarray  # (N, 3, 3) float32, pixels
    cam_to_ego: np.ndarray  # (N, 4, 4) float64, OpenCV camera -> ego
    post_rot: np.ndarray  # (N, 3, 3) float32
    post_tran: np.ndarray  # (N, 3) float32
    ego_to_global: np.ndarray  # (4, 4) float64, the simulated pose
    ego_status: np.ndarray  # (9,) float64, accel xyz, rotation rate xyz, velocity xyz, ego axes
    command: int  # index into resworld.commands.COMMANDS, from the route ahead
    privileged: PrivilegedView | None = None  # only for the reference planner


@runtime_checkable
class Planner(Protocol):
    """A driving policy under test. One ``start`` per episode, ``plan`` per replanning step.

    ``plan`` returns (6, 2) float64 waypoints (absolute positions, not offsets) at
    0.5 ... 3.0 s in the planning frame of the ego at plan time (x right, y forward).
    A planner with a true ``privileged`` attribute (the reference planner) is given
    ``PlannerInput.privileged``; every other planner gets None there.
    """

    name: str

    def start(self, episode_id: str) -> None: ...

    def plan(self, inp: PlannerInput) -> np.ndarray: ...

    def finish(self) -> None: ...


def check_plan(plan: np.ndarray) -> np.ndarray:
    """A planner's output as (6, 2) float64, or ValueError naming what is wrong."""
    arr = np.asarray(plan, dtype=np.float64)
    if arr.shape != (PLAN_STEPS, 2):
        raise ValueError(f"plan must have shape ({PLAN_STEPS}, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("plan has non-finite waypoints")
    return arr
