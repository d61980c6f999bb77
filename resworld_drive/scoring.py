"""Scores of a driven trajectory: NAVSIM's PDM score and Bench2Drive's driving score.

Two published scores, each built from small functions over simulated ego states and
agent boxes (world frame, metres, radians from the x-axis), as NAVSIM's scorer is:

* **PDM score** (NAVSIM v1; Dauner et al. 2024, "NAVSIM: Data-Driven Non-Reactive
  Autonomous Vehicle Simulation and Benchmarking"; ``pdm_scorer.py``,
  ``pdm_comfort_metrics.py``, ``pdm_scorer_utils.py``). The planned trajectory, tracked
  by the simulated ego at 10 Hz against the logged (non-reactive) agents, is scored as
  ``PDMS = NC * DAC * (5 TTC + 5 EP + 2 C) / 12``:

  - NC, no at-fault collision: 0 for an at-fault collision with a vehicle or a
    pedestrian, 0.5 with a static object, minimum over the steps. A contact is classed
    as nuPlan's ``get_collision_type`` does: ego stopped (speed <= 0.05 m/s) -> not at
    fault; the other stopped (or a static object) -> at fault; the other behind the
    ego (> 150 deg off its heading) -> rear, not at fault; the ego's front edge touches
    it -> front, at fault; else lateral, at fault only while the ego is in multiple
    lanes or off the drivable area. Agents already in contact at the first step are
    ignored, and an agent whose contact was not the ego's fault is ignored from then
    on (NAVSIM's ``collided_track_ids``).
  - DAC, drivable area compliance: 0 if a corner of the ego's box is ever outside the
    drivable area (NAVSIM tests the four corners), else 1.
  - TTC, time to collision within bound: 0 if at some step of a moving ego (speed >=
    5e-3 m/s) the ego box moved on at its constant speed and heading by 0.0, 0.3, 0.6
    and 0.9 s (NAVSIM's ``np.arange(0, 10, 3)`` steps of 0.1 s; the 1 s projection has
    no 1.0 s sample) overlaps an agent at that future step that is ahead (< 30 deg off
    the heading) or, while the ego is in multiple lanes, off the drivable area or in an
    intersection, not behind (<= 150 deg); agents ignored as for NC, and an overlapped
    agent that fails the test is ignored from then on. Agents past the end of their
    log move on at their last speed and heading (NAVSIM's log extends past the horizon).
    States sampled at another step than 0.1 s use the nearest steps to those times.
  - EP, ego progress: progress along the route centreline (end minus start projection,
    negative clipped to 0; each state is projected near the previous one, which is
    NAVSIM's nearest-point projection wherever the route does not pass the same place
    twice, and follows the route in order where it does) times the multipliers NC * DAC,
    divided by the best such
    value of the privileged reference planner's proposals and of the trajectory
    itself; 1 where that best is not over 5 m; in [0, 1].
  - C, comfort: 1 if, over the whole trajectory, longitudinal acceleration is in
    (-4.05, 2.40) m/s^2, |lateral acceleration| < 4.89 m/s^2, |jerk| < 8.37 m/s^3,
    |longitudinal jerk| < 4.13 m/s^3, |yaw rate| < 0.95 rad/s and |yaw acceleration|
    < 1.93 rad/s^2, each derivative from Savitzky-Golay fits as NAVSIM takes them
    (:func:`comfort_signals` states the windows).

* **Driving score** (Bench2Drive, Jia et al. 2024, with the CARLA leaderboard 2.0's
  scoring, ``statistics_manager.py`` and ``atomic_criteria.py``): ``DS = route
  completion x the product over infraction instances of their penalty`` (pedestrian
  collision 0.50, vehicle 0.60, static object 0.65, red light 0.70, stop sign 0.80).
  Route completion is the share of the route driven, where the part driven with the
  footprint centre off the drivable area does not count (the leaderboard's off-road
  rule; its statistics manager applies the same share as a ``1 - share`` factor); a
  route is completed, as ``RouteCompletionTest`` has it, past 99 % of its length and
  within 10 m of its end. Success: route completed, no infraction, nothing off road.
  Two documented differences from CARLA: (1) our agents replay a log and cannot avoid
  the ego, so a collision counts only when NAVSIM's at-fault rule above says it was
  the ego's fault; (2) one contact with an agent, over however many consecutive steps,
  is one infraction, and a new contact with the same agent within 5 s of the last
  counted one (``CollisionTest.MAX_ID_TIME``) is the same infraction (CARLA's other
  filter, any collision within 5 m of the last one's place, is not applied: two agents
  hit side by side are two infractions). A red-light
  infraction is the footprint centre's path crossing a stop line during a step that
  ends with that line's light red; the same line crossed again right after (no other
  red-light infraction between) is not counted twice (``RunningRedLightTest``'s
  last-light rule). The synthetic world has no stop signs, so ``stop_sign`` is never
  produced; its penalty is listed for completeness.

The ahead/behind angles are measured, as in NAVSIM, from the ego's rear axle
(``EgoTrajectory.rear_axle_offset_m`` behind the box centre). Agents and signals share
the ego's time steps: step ``t`` of ``AgentTracks`` and of
``Signals.red`` is the instant ``EgoTrajectory.time_s[t]``. Boxes are ``[x, y, length,
width, heading]`` with ``(x, y)`` the box centre; corners are ordered front-left,
rear-left, rear-right, front-right, so a polygon's first and fourth vertices span the
front edge (NAVSIM's ``BBCoordsIndex`` order).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.geometry.base import BaseGeometry

# ---------------------------------------------------------------- constants

KIND_VEHICLE = 0
KIND_PEDESTRIAN = 1
KIND_STATIC = 2
AGENT_KINDS = (KIND_VEHICLE, KIND_PEDESTRIAN, KIND_STATIC)

# nuPlan CollisionType names, as NAVSIM's get_collision_type returns them
STOPPED_EGO = "stopped_ego"
STOPPED_TRACK = "stopped_track"
ACTIVE_REAR = "active_rear"
ACTIVE_FRONT = "active_front"
ACTIVE_LATERAL = "active_lateral"

COLLISION_STOPPED_SPEED = 5e-2  # m/s, get_collision_type's stopped_speed_threshold
TTC_STOPPED_SPEED = 5e-3  # m/s, PDMScorerConfig.stopped_speed_threshold
AHEAD_DEG = 30.0  # nuPlan is_agent_ahead angle_tolerance
BEHIND_DEG = 150.0  # nuPlan is_agent_behind angle_tolerance
TTC_PROJECTION_S = (0.0, 0.3, 0.6, 0.9)  # NAVSIM np.arange(0, 10, 3) x 0.1 s
STATIC_COLLISION_SCORE = 0.5  # NC for an at-fault collision with a non-agent object
PROGRESS_THRESHOLD_M = 5.0  # PDMScorerConfig.progress_distance_threshold
TTC_WEIGHT, PROGRESS_WEIGHT, COMFORT_WEIGHT = 5.0, 5.0, 2.0

# pdm_comfort_metrics.py bounds (strict inequalities, as _within_bound)
MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40  # m/s^2
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_ABS_JERK = 8.37  # m/s^3, of the acceleration magnitude
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_YAW_RATE = 0.95  # rad/s
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2
COMFORT_DECIMALS = 8  # NAVSIM rounds every comfort signal before the bound test

# CARLA leaderboard 2.0 / Bench2Drive
PENALTIES: Mapping[str, float] = MappingProxyType({
    "collision_pedestrian": 0.50,
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "red_light": 0.70,
    "stop_sign": 0.80,
})
COLLISION_INFRACTION: Mapping[int, str] = MappingProxyType({
    KIND_VEHICLE: "collision_vehicle",
    KIND_PEDESTRIAN: "collision_pedestrian",
    KIND_STATIC: "collision_static",
})
SAME_AGENT_WINDOW_S = 5.0  # CollisionTest.MAX_ID_TIME
ROUTE_COMPLETED_FRACTION = 0.99  # RouteCompletionTest.PERCENTAGE_THRESHOLD
ROUTE_END_DISTANCE_M = 10.0  # RouteCompletionTest.DISTANCE_THRESHOLD

# Route tracking: a state is projected onto the part of the route within this many
# metres (plus 1.5x the distance driven in the step) of the previous projection, so a
# route that passes the same place twice (a loop round a block, an intersection crossed
# twice) is followed in order instead of jumping to its other visit.
TRACK_SLACK_M = 2.0
TRACK_STEP_FACTOR = 1.5
NEAREST_PAD_M = 10.0  # route segments this close to a chunk of states are searched at once
NEAREST_CHUNK = 64  # states per vectorised nearest-point search


# ---------------------------------------------------------------- validation


def _float_array(name: str, value: Any, ndim: int) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)  # a copy: the caller's array stays theirs
    if arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    return arr


def _finite(name: str, arr: np.ndarray, where: np.ndarray | None = None) -> None:
    values = arr if where is None else arr[where]
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name} has non-finite values")


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _scalar(name: str, value: Any, *, positive: bool = False, unit: bool = False) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out}")
    if positive and out <= 0.0:
        raise ValueError(f"{name} must be > 0, got {out}")
    if unit and not 0.0 <= out <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {out}")
    return out


# ---------------------------------------------------------------- boxes


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes (..., 5) ``[x, y, length, width, heading]``.

    Order front-left, rear-left, rear-right, front-right (NAVSIM's ``BBCoordsIndex``).
    """
    b = np.asarray(boxes, dtype=np.float64)
    if b.shape[-1] != 5:
        raise ValueError(f"boxes must have a last dimension of 5 [x, y, length, width, heading], got {b.shape}")
    c, s = np.cos(b[..., 4]), np.sin(b[..., 4])
    fx, fy = c * b[..., 2] / 2, s * b[..., 2] / 2  # half length along the heading
    lx, ly = -s * b[..., 3] / 2, c * b[..., 3] / 2  # half width to the left
    x, y = b[..., 0], b[..., 1]
    return np.stack([
        np.stack([x + fx + lx, y + fy + ly], axis=-1),
        np.stack([x - fx + lx, y - fy + ly], axis=-1),
        np.stack([x - fx - lx, y - fy - ly], axis=-1),
        np.stack([x + fx - lx, y + fy - ly], axis=-1),
    ], axis=-2)


def box_polygons(boxes: np.ndarray) -> np.ndarray:
    """Shapely polygons (...) of oriented boxes (..., 5), vectorised (shapely 2)."""
    return shapely.polygons(box_corners(boxes))


def box_polygon(x: float, y: float, length: float, width: float, heading: float) -> Polygon:
    """One oriented box as a shapely polygon (corner order as :func:`box_corners`)."""
    return shapely.polygons(box_corners(np.array([x, y, length, width, heading], dtype=np.float64)))


# ---------------------------------------------------------------- inputs


@dataclass(frozen=True, eq=False)
class EgoTrajectory:
    """Simulated ego states, world frame.

    ``time_s`` (T,) strictly increasing seconds; ``xy`` (T, 2) footprint (box) centre,
    metres; ``heading`` (T,) radians; ``speed`` (T,) m/s along the heading; ``length``,
    ``width`` the footprint, metres; ``rear_axle_offset_m`` how far the rear axle lies
    behind the box centre: NAVSIM measures the ahead/behind angles from the rear axle,
    so this reference point is used for them (0 uses the box centre).
    """

    time_s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: float
    width: float
    rear_axle_offset_m: float = 0.0
    corners: np.ndarray = field(init=False, repr=False)  # (T, 4, 2)

    def __post_init__(self) -> None:
        time_s = _float_array("EgoTrajectory.time_s", self.time_s, 1)
        n = time_s.shape[0]
        if n < 2:
            raise ValueError(f"EgoTrajectory.time_s needs at least 2 states, got {n}")
        xy = _float_array("EgoTrajectory.xy", self.xy, 2)
        if xy.shape != (n, 2):
            raise ValueError(f"EgoTrajectory.xy must have shape ({n}, 2), got {xy.shape}")
        heading = _float_array("EgoTrajectory.heading", self.heading, 1)
        if heading.shape != (n,):
            raise ValueError(f"EgoTrajectory.heading must have shape ({n},), got {heading.shape}")
        speed = _float_array("EgoTrajectory.speed", self.speed, 1)
        if speed.shape != (n,):
            raise ValueError(f"EgoTrajectory.speed must have shape ({n},), got {speed.shape}")
        for name, arr in (("time_s", time_s), ("xy", xy), ("heading", heading), ("speed", speed)):
            _finite(f"EgoTrajectory.{name}", arr)
        if not np.all(np.diff(time_s) > 0):
            raise ValueError("EgoTrajectory.time_s must be strictly increasing")
        if np.any(speed < 0):
            raise ValueError("EgoTrajectory.speed must be >= 0 (speed along the heading)")
        length = _scalar("EgoTrajectory.length", self.length, positive=True)
        width = _scalar("EgoTrajectory.width", self.width, positive=True)
        offset = _scalar("EgoTrajectory.rear_axle_offset_m", self.rear_axle_offset_m)
        box = np.column_stack([xy, np.full(n, length), np.full(n, width), heading])
        for name, value in (("time_s", _readonly(time_s)), ("xy", _readonly(xy)),
                            ("heading", _readonly(heading)), ("speed", _readonly(speed)),
                            ("length", length), ("width", width), ("rear_axle_offset_m", offset),
                            ("corners", _readonly(box_corners(box)))):
            object.__setattr__(self, name, value)

    @property
    def n_steps(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def dt(self) -> float:
        """Mean step, seconds (NAVSIM assumes equally spaced states and uses the mean)."""
        return float((self.time_s[-1] - self.time_s[0]) / (self.n_steps - 1))

    def reference_xy(self) -> np.ndarray:
        """(T, 2) the point the ahead/behind angles are measured from (rear axle)."""
        direction = np.column_stack([np.cos(self.heading), np.sin(self.heading)])
        return self.xy - self.rear_axle_offset_m * direction


@dataclass(frozen=True, eq=False)
class AgentTracks:
    """Logged agents on the ego's time steps (step ``t`` = ``EgoTrajectory.time_s[t]``).

    ``boxes`` (T_a, A, 5) ``[x, y, length, width, heading]`` box centre, world frame;
    ``valid`` (T_a, A) bool, whether the agent exists at that step (boxes may be NaN
    where not); ``speed`` (T_a, A) m/s; ``kind`` (A,) int8: 0 vehicle (parked ones too),
    1 pedestrian, 2 static object (a building, a barrier: NAVSIM's static objects, which
    cost NC 0.5 rather than 0). ``T_a >= T`` (the ego's steps); extra steps serve the
    TTC projection past the trajectory's end.
    """

    boxes: np.ndarray
    valid: np.ndarray
    speed: np.ndarray
    kind: np.ndarray

    def __post_init__(self) -> None:
        boxes = _float_array("AgentTracks.boxes", self.boxes, 3)
        if boxes.shape[2] != 5:
            raise ValueError(f"AgentTracks.boxes must have shape (T, A, 5), got {boxes.shape}")
        t, a = boxes.shape[:2]
        valid = np.array(self.valid)
        if valid.shape != (t, a):
            raise ValueError(f"AgentTracks.valid must have shape ({t}, {a}), got {valid.shape}")
        if valid.dtype != np.bool_:
            raise ValueError(f"AgentTracks.valid must be bool, got {valid.dtype}")
        speed = _float_array("AgentTracks.speed", self.speed, 2)
        if speed.shape != (t, a):
            raise ValueError(f"AgentTracks.speed must have shape ({t}, {a}), got {speed.shape}")
        kind = np.array(self.kind)
        if kind.shape != (a,):
            raise ValueError(f"AgentTracks.kind must have shape ({a},), got {kind.shape}")
        if kind.size and (not np.issubdtype(kind.dtype, np.integer) or not np.isin(kind, AGENT_KINDS).all()):
            raise ValueError(f"AgentTracks.kind must hold integers in {AGENT_KINDS}, got {np.unique(kind)}")
        _finite("AgentTracks.boxes", boxes, valid)
        _finite("AgentTracks.speed", speed, valid)
        if np.any(boxes[valid][:, 2:4] <= 0):
            raise ValueError("AgentTracks.boxes has a length or width <= 0 at a valid entry")
        for name, value in (("boxes", boxes), ("valid", valid), ("speed", speed),
                            ("kind", kind.astype(np.int8))):
            object.__setattr__(self, name, _readonly(value))

    @property
    def n_steps(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def n_agents(self) -> int:
        return int(self.boxes.shape[1])

    @classmethod
    def empty(cls, n_steps: int) -> AgentTracks:
        """No agents over ``n_steps`` steps."""
        return cls(np.zeros((n_steps, 0, 5)), np.zeros((n_steps, 0), bool), np.zeros((n_steps, 0)),
                   np.zeros(0, np.int8))


def _is_polygonal(geom: Any) -> bool:
    return isinstance(geom, BaseGeometry) and geom.geom_type in ("Polygon", "MultiPolygon")


@dataclass(frozen=True, eq=False)
class MapView:
    """The map as the scores see it (world frame).

    ``drivable``: the drivable area (Polygon or MultiPolygon); ``lanes``: one polygon
    per lane (NAVSIM's lanes and lane connectors, for the "in multiple lanes" test);
    ``route``: the route centreline, from its start; ``intersections``: junction areas
    (NAVSIM's INTERSECTION layer, where TTC also counts agents beside the ego).
    """

    drivable: BaseGeometry
    lanes: Sequence[Polygon]
    route: LineString
    intersections: Sequence[Polygon] = ()
    _lane_tree: shapely.STRtree = field(init=False, repr=False)
    _junctions: BaseGeometry = field(init=False, repr=False)
    _route_xy: np.ndarray = field(init=False, repr=False)
    _route_s: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not _is_polygonal(self.drivable) or self.drivable.is_empty:
            raise ValueError(f"MapView.drivable must be a non-empty Polygon or MultiPolygon, got {self.drivable!r:.60}")
        lanes = tuple(self.lanes)
        for i, lane in enumerate(lanes):
            if not isinstance(lane, Polygon) or lane.is_empty:
                raise ValueError(f"MapView.lanes[{i}] must be a non-empty Polygon, got {lane!r:.60}")
        junctions = tuple(self.intersections)
        for i, junction in enumerate(junctions):
            if not _is_polygonal(junction):
                raise ValueError(f"MapView.intersections[{i}] must be a Polygon, got {junction!r:.60}")
        if not isinstance(self.route, LineString) or self.route.is_empty or self.route.length <= 0:
            raise ValueError(f"MapView.route must be a LineString of positive length, got {self.route!r:.60}")
        route_xy = shapely.get_coordinates(self.route)
        route_s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route_xy, axis=0).T))])
        # prepared geometries answer the many point-in-area queries of every score
        shapely.prepare(self.drivable)
        union = shapely.union_all(junctions) if junctions else shapely.Polygon()
        shapely.prepare(union)
        for name, value in (("lanes", lanes), ("intersections", junctions),
                            ("_lane_tree", shapely.STRtree(lanes)), ("_junctions", union),
                            ("_route_xy", _readonly(route_xy)), ("_route_s", _readonly(route_s))):
            object.__setattr__(self, name, value)


@dataclass(frozen=True, eq=False)
class Signals:
    """Traffic lights: ``stop_lines`` (L LineStrings) and ``red`` (T, L) bool, where
    ``red[t, l]`` says the light of stop line ``l`` is red at ego step ``t``."""

    stop_lines: Sequence[LineString]
    red: np.ndarray

    def __post_init__(self) -> None:
        lines = tuple(self.stop_lines)
        for i, line in enumerate(lines):
            if not isinstance(line, LineString) or line.is_empty:
                raise ValueError(f"Signals.stop_lines[{i}] must be a non-empty LineString, got {line!r:.60}")
        red = np.array(self.red)
        if red.ndim != 2 or red.shape[1] != len(lines):
            raise ValueError(f"Signals.red must have shape (T, {len(lines)}), got {red.shape}")
        if red.dtype != np.bool_:
            raise ValueError(f"Signals.red must be bool, got {red.dtype}")
        object.__setattr__(self, "stop_lines", lines)
        object.__setattr__(self, "red", _readonly(red))

    @classmethod
    def none(cls, n_steps: int) -> Signals:
        """No traffic lights over ``n_steps`` steps."""
        return cls((), np.zeros((n_steps, 0), bool))


# ---------------------------------------------------------------- outputs


@dataclass(frozen=True)
class Collision:
    """One contact of the ego with an agent (its first step; consecutive steps merge).

    ``collision_type`` is nuPlan's class (``stopped_ego``, ``stopped_track``,
    ``active_rear``, ``active_front``, ``active_lateral``); ``at_fault`` NAVSIM's verdict;
    ``xy`` the ego's box centre then.
    """

    step: int
    time_s: float
    agent: int
    kind: int
    collision_type: str
    at_fault: bool
    xy: tuple[float, float]


@dataclass(frozen=True)
class Infraction:
    """One penalised event of the driving score (``kind`` a key of :data:`PENALTIES`).

    ``agent``: the agent hit (collisions), else None; ``stop_line``: the line run (red
    lights), else None; ``xy`` the ego's box centre at ``time_s`` (step ``step``).
    """

    kind: str
    time_s: float
    xy: tuple[float, float]
    agent: int | None
    step: int = 0
    stop_line: int | None = None


@dataclass(frozen=True)
class PdmResult:
    """A trajectory's PDM score and its sub-scores (NAVSIM v1).

    ``progress_m``: raw progress along the route (end minus start projection, metres);
    ``reference_progress_m``: the normaliser EP used (best multiplier-weighted progress
    of the reference proposals and of this trajectory); ``ttc_time_s``: time of the
    first TTC violation or None; ``comfort_failed``: the comfort bounds broken.
    """

    nc: float
    dac: float
    ttc: float
    ep: float
    comfort: float
    pdms: float
    progress_m: float
    reference_progress_m: float
    collisions: tuple[Collision, ...]
    ttc_time_s: float | None
    comfort_failed: tuple[str, ...]

    def as_row(self) -> dict[str, float | int | str]:
        """One table row (NAVSIM reports per-scenario rows before any mean)."""
        return {
            "nc": self.nc, "dac": self.dac, "ttc": self.ttc, "ep": self.ep, "comfort": self.comfort,
            "pdms": self.pdms, "progress_m": self.progress_m, "reference_progress_m": self.reference_progress_m,
            "at_fault_collisions": sum(c.at_fault for c in self.collisions),
            "comfort_failed": ";".join(self.comfort_failed),
        }


@dataclass(frozen=True)
class ClosedLoopResult:
    """An episode's Bench2Drive driving score and its parts.

    ``route_completion`` in [0, 1] (off-road share removed); ``penalty`` the product of
    the infractions' factors; ``off_road_m`` route progress made with the footprint
    centre off the drivable area; ``progress_m`` all route progress made (metres);
    ``route_completed`` whether the end was reached (> 99 % and within 10 m).
    """

    route_completion: float
    infractions: tuple[Infraction, ...]
    penalty: float
    driving_score: float
    success: bool
    off_road_m: float
    progress_m: float
    route_completed: bool
    collisions: tuple[Collision, ...]

    def counts(self) -> dict[str, int]:
        """Number of infractions of every penalised kind (zeros included)."""
        return {kind: sum(i.kind == kind for i in self.infractions) for kind in PENALTIES}

    def as_row(self) -> dict[str, float | int | str]:
        """One table row (per episode, before any mean)."""
        return {
            "route_completion": self.route_completion, "penalty": self.penalty,
            "driving_score": self.driving_score, "success": int(self.success),
            "off_road_m": self.off_road_m, "progress_m": self.progress_m,
            "route_completed": int(self.route_completed), **self.counts(),
        }


# ---------------------------------------------------------------- shared geometry


def _check_agents(ego: EgoTrajectory, agents: AgentTracks) -> None:
    if agents.n_steps < ego.n_steps:
        raise ValueError(f"AgentTracks.boxes has {agents.n_steps} steps, the ego trajectory {ego.n_steps}: "
                         "agents must cover every ego step")


def _ego_areas(ego: EgoTrajectory, map_view: MapView) -> tuple[np.ndarray, np.ndarray]:
    """Per step: (in multiple lanes, off the drivable area), NAVSIM's ``_calculate_ego_area``.

    Multiple lanes: more than one lane holds a corner and no lane holds all four.
    Off the drivable area: some corner lies in no drivable polygon (boundary counts in).
    """
    n = ego.n_steps
    pts = ego.corners.reshape(-1, 2)
    on_road = shapely.intersects_xy(map_view.drivable, pts[:, 0], pts[:, 1]).reshape(n, 4)
    off_road = ~on_road.all(axis=1)
    multi = np.zeros(n, dtype=bool)
    n_lanes = len(map_view.lanes)
    if n_lanes:
        point_idx, lane_idx = map_view._lane_tree.query(shapely.points(pts), predicate="intersects")
        if point_idx.size:
            keys, corner_count = np.unique((point_idx // 4) * n_lanes + lane_idx, return_counts=True)
            step = keys // n_lanes
            lanes_touched = np.bincount(step, minlength=n)
            one_lane_holds_all = np.bincount(step, weights=corner_count == 4, minlength=n) > 0
            multi = (lanes_touched > 1) & ~one_lane_holds_all
    return multi, off_road


def _relative_angle(ref_x: float, ref_y: float, heading: float, x: float, y: float) -> float:
    """Angle (rad) between the heading at (ref_x, ref_y) and the direction to (x, y)
    (nuPlan's ``get_agent_relative_angle``); NaN where the points coincide, as there, so
    that the point is then neither ahead nor behind."""
    vx, vy = x - ref_x, y - ref_y
    norm = math.hypot(vx, vy)
    if norm == 0.0:
        return math.nan
    cos = (vx * math.cos(heading) + vy * math.sin(heading)) / norm
    return math.acos(min(1.0, max(-1.0, cos)))


def _ahead(angle: float) -> bool:
    return angle < math.radians(AHEAD_DEG)


def _behind(angle: float) -> bool:
    return angle > math.radians(BEHIND_DEG)


def _radius(length: np.ndarray | float, width: np.ndarray | float) -> np.ndarray:
    return np.hypot(length, width) / 2


def _overlaps(ego_corners: np.ndarray, ego_xy: np.ndarray, ego_radius: float, boxes: np.ndarray,
              valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(step, agent, agent polygon) of every overlap of the ego (S, 4, 2) with agent
    boxes (S, A, 5), in step-then-agent order. Centre distances cut the polygon tests
    down to the pairs whose circumscribed circles meet."""
    with np.errstate(invalid="ignore"):
        dist = np.hypot(boxes[..., 0] - ego_xy[:, None, 0], boxes[..., 1] - ego_xy[:, None, 1])
        near = valid & (dist <= ego_radius + _radius(boxes[..., 2], boxes[..., 3]) + 1e-9)
    steps, idx = np.nonzero(near)
    if steps.size == 0:
        return steps, idx, np.empty(0, dtype=object)
    polys = box_polygons(boxes[steps, idx])
    hit = shapely.intersects(shapely.polygons(ego_corners[steps]), polys)
    return steps[hit], idx[hit], polys[hit]


def _initially_colliding(ego: EgoTrajectory, agents: AgentTracks) -> set[int]:
    """Agents in contact with the ego at its first step (NAVSIM ignores them throughout)."""
    _, idx, _ = _overlaps(ego.corners[:1], ego.xy[:1], float(_radius(ego.length, ego.width)),
                          agents.boxes[:1], agents.valid[:1])
    return {int(i) for i in idx}


def _collision_type(ego: EgoTrajectory, ref_xy: np.ndarray, t: int, agents: AgentTracks, a: int,
                    agent_poly: Polygon) -> str:
    """nuPlan's collision class of a contact at step ``t`` (NAVSIM ``get_collision_type``);
    ``ref_xy`` (T, 2) the ego's reference point (:meth:`EgoTrajectory.reference_xy`)."""
    if ego.speed[t] <= COLLISION_STOPPED_SPEED:
        return STOPPED_EGO
    if agents.kind[a] == KIND_STATIC or agents.speed[t, a] <= COLLISION_STOPPED_SPEED:
        return STOPPED_TRACK
    x, y = agents.boxes[t, a, :2].tolist()
    if _behind(_relative_angle(*ref_xy[t].tolist(), float(ego.heading[t]), x, y)):
        return ACTIVE_REAR
    front_edge = LineString([ego.corners[t, 0], ego.corners[t, 3]])
    if front_edge.intersects(agent_poly):
        return ACTIVE_FRONT
    return ACTIVE_LATERAL


def _contacts(ego: EgoTrajectory, agents: AgentTracks, multi: np.ndarray,
              off_road: np.ndarray) -> tuple[list[Collision], list[tuple[int, int]]]:
    """Every contact event and the at-fault contact steps ``(step, agent)``, in time order.

    NAVSIM's bookkeeping: agents colliding at step 0 are ignored; an agent whose contact
    was not the ego's fault is ignored from then on; at-fault contacts keep counting.
    """
    _check_agents(ego, agents)
    n = ego.n_steps
    steps, idx, polys = _overlaps(ego.corners, ego.xy, float(_radius(ego.length, ego.width)),
                                  agents.boxes[:n], agents.valid[:n])
    ignored = {int(a) for t, a in zip(steps, idx) if t == 0}
    ref_xy = ego.reference_xy()
    events: list[Collision] = []
    at_fault_steps: list[tuple[int, int]] = []
    last_fault_step: dict[int, int] = {}
    for t, a, poly in zip(steps.tolist(), idx.tolist(), polys):
        if a in ignored:
            continue
        ctype = _collision_type(ego, ref_xy, t, agents, a, poly)
        fault = ctype in (ACTIVE_FRONT, STOPPED_TRACK) or (ctype == ACTIVE_LATERAL and bool(multi[t] or off_road[t]))
        if not fault:
            ignored.add(a)  # never counted again, whatever follows
        else:
            at_fault_steps.append((t, a))
            continuing = last_fault_step.get(a) == t - 1
            last_fault_step[a] = t
            if continuing:
                continue  # the same contact, one step on: one event
        events.append(Collision(t, float(ego.time_s[t]), a, int(agents.kind[a]), ctype, fault,
                                (float(ego.xy[t, 0]), float(ego.xy[t, 1]))))
    return events, at_fault_steps


# ---------------------------------------------------------------- PDM sub-scores


def _no_at_fault_collision(ego: EgoTrajectory, agents: AgentTracks, multi: np.ndarray,
                           off_road: np.ndarray) -> tuple[float, list[Collision]]:
    events, at_fault_steps = _contacts(ego, agents, multi, off_road)
    score = 1.0
    for _, a in at_fault_steps:
        score = min(score, STATIC_COLLISION_SCORE if agents.kind[a] == KIND_STATIC else 0.0)
    return score, events


def no_at_fault_collision(ego: EgoTrajectory, agents: AgentTracks, map_view: MapView) -> tuple[float, list[Collision]]:
    """NC (1, 0.5 or 0) and the contact events (at fault or not), NAVSIM's rule.

    0 for an at-fault collision with a vehicle or pedestrian, 0.5 with a static object,
    the minimum over the steps; see the module docstring for the at-fault classes.
    """
    multi, off_road = _ego_areas(ego, map_view)
    return _no_at_fault_collision(ego, agents, multi, off_road)


def drivable_area_compliance(ego: EgoTrajectory, map_view: MapView) -> float:
    """DAC: 0 if a corner of the ego's box ever leaves the drivable area, else 1 (NAVSIM)."""
    _, off_road = _ego_areas(ego, map_view)
    return 0.0 if off_road.any() else 1.0


def _agents_over(agents: AgentTracks, n_steps: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Agent boxes and validity over ``n_steps`` steps: the log, then each agent valid at
    the log's last step moved on at its last speed and heading (constant velocity)."""
    if n_steps <= agents.n_steps:
        return agents.boxes[:n_steps], agents.valid[:n_steps]
    extra = n_steps - agents.n_steps
    last = agents.boxes[-1]
    speed = np.where(agents.valid[-1], agents.speed[-1], 0.0)  # invalid entries may hold NaN
    ahead = (np.arange(1, extra + 1) * dt)[:, None] * speed[None, :]  # (extra, A) metres
    moved = np.repeat(last[None], extra, axis=0)
    moved[..., 0] += ahead * np.cos(last[:, 4])
    moved[..., 1] += ahead * np.sin(last[:, 4])
    boxes = np.concatenate([agents.boxes, moved], axis=0)
    valid = np.concatenate([agents.valid, np.repeat(agents.valid[-1:], extra, axis=0)], axis=0)
    return boxes, valid


def _ttc_violation(ego: EgoTrajectory, agents: AgentTracks, map_view: MapView, multi: np.ndarray,
                   off_road: np.ndarray) -> float | None:
    """Time of the first TTC violation (NAVSIM ``_calculate_ttc``), None if there is none."""
    _check_agents(ego, agents)
    n, dt = ego.n_steps, ego.dt
    offsets = sorted({round(tau / dt) for tau in TTC_PROJECTION_S})  # 0, 3, 6, 9 steps at 10 Hz
    boxes, valid = _agents_over(agents, n + offsets[-1], dt)
    moving = ego.speed >= TTC_STOPPED_SPEED
    velocity = ego.speed[:, None] * np.column_stack([np.cos(ego.heading), np.sin(ego.heading)])  # (T, 2)
    radius = float(_radius(ego.length, ego.width))
    hits = []  # per projection: (step, projection index, agent, agent centre x, y) columns
    for j, k in enumerate(offsets):
        shift = velocity * (k * dt)
        step_boxes = boxes[k:k + n]
        steps, idx, _ = _overlaps(ego.corners + shift[:, None, :], ego.xy + shift, radius, step_boxes,
                                  valid[k:k + n] & moving[:, None])
        centre = step_boxes[steps, idx, :2]
        hits.append(np.column_stack([steps, np.full(len(steps), j), idx, centre]))
    found = np.concatenate(hits)
    if found.shape[0] == 0:
        return None
    found = found[np.lexsort((found[:, 2], found[:, 1], found[:, 0]))]  # NAVSIM's loop order: step, projection, agent
    ref_xy = ego.reference_xy()
    in_junction = shapely.intersects_xy(map_view._junctions, ref_xy[:, 0], ref_xy[:, 1])
    ignored = _initially_colliding(ego, agents)
    for t, _, a, x, y in found.tolist():
        t, a = int(t), int(a)
        if a in ignored:
            continue
        angle = _relative_angle(*ref_xy[t].tolist(), float(ego.heading[t]), x, y)
        beside_counts = bool(multi[t] or off_road[t] or in_junction[t])
        if _ahead(angle) or (beside_counts and not _behind(angle)):
            return float(ego.time_s[t])
        ignored.add(a)
    return None


def time_to_collision(ego: EgoTrajectory, agents: AgentTracks, map_view: MapView) -> float:
    """TTC within bound: 0 if the 1 s constant-velocity projection would hit an agent
    at some step (NAVSIM's rule, module docstring), else 1."""
    multi, off_road = _ego_areas(ego, map_view)
    return 0.0 if _ttc_violation(ego, agents, map_view, multi, off_road) is not None else 1.0


def _project_in_window(route_xy: np.ndarray, route_s: np.ndarray, point: np.ndarray, lo: float,
                       hi: float) -> float:
    """Arc length of the point of the route between arc lengths lo and hi nearest ``point``."""
    lo, hi = max(lo, 0.0), min(hi, float(route_s[-1]))
    first = max(int(np.searchsorted(route_s, lo, side="right")) - 1, 0)
    last = min(max(int(np.searchsorted(route_s, hi, side="left")), first + 1), len(route_s) - 1)
    a, b = route_xy[first:last], route_xy[first + 1:last + 1]
    d = b - a
    seg2 = np.einsum("ij,ij->i", d, d)
    u = np.clip(np.einsum("ij,ij->i", point - a, d) / np.where(seg2 > 0, seg2, 1.0), 0.0, 1.0)
    foot = a + u[:, None] * d
    best = int(np.argmin(np.einsum("ij,ij->i", foot - point, foot - point)))
    return float(np.clip(route_s[first + best] + u[best] * math.sqrt(seg2[best]), lo, hi))


def _nearest_on_route(route_xy: np.ndarray, route_s: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and distance (T,) of each state's nearest route point among the route
    segments that come within ``NEAREST_PAD_M`` of the states' bounding box (inf where
    none does): exactly the global nearest wherever that distance is <= the pad."""
    s_near, d_near = np.full(len(xy), np.nan), np.full(len(xy), np.inf)
    a, b = route_xy[:-1], route_xy[1:]
    seg_lo, seg_hi = np.minimum(a, b), np.maximum(a, b)
    for first in range(0, len(xy), NEAREST_CHUNK):
        pts = xy[first:first + NEAREST_CHUNK]
        lo, hi = pts.min(axis=0) - NEAREST_PAD_M, pts.max(axis=0) + NEAREST_PAD_M
        near = np.nonzero(np.all((seg_hi >= lo) & (seg_lo <= hi), axis=1))[0]
        if near.size == 0:
            continue
        ax, ay = a[near, 0], a[near, 1]
        dx, dy = b[near, 0] - ax, b[near, 1] - ay  # (K,)
        seg2 = dx * dx + dy * dy
        rx, ry = pts[:, :1] - ax, pts[:, 1:] - ay  # (P, K); components apart: numpy reduces a size-2 axis slowly
        u = np.clip((rx * dx + ry * dy) / np.where(seg2 > 0, seg2, 1.0), 0.0, 1.0)
        gx, gy = rx - u * dx, ry - u * dy
        dist2 = gx * gx + gy * gy
        best = np.argmin(dist2, axis=1)
        rows = np.arange(len(pts))
        s_near[first:first + len(pts)] = route_s[near[best]] + u[rows, best] * np.sqrt(seg2[best])
        d_near[first:first + len(pts)] = np.sqrt(dist2[rows, best])
    return s_near, d_near


def _track_route(route: LineString, route_xy: np.ndarray, route_s: np.ndarray, xy: np.ndarray,
                 start_s: float | None) -> np.ndarray:
    """Arc length (T,) of every state along the route, each projected near the previous.

    The first state is projected on the whole route, or near ``start_s`` if given. Each
    state takes its nearest route point when that lies within the window round the
    previous state's (the window's nearest then), else the window's nearest is searched.
    """
    s_near, d_near = _nearest_on_route(route_xy, route_s, xy)
    step = np.concatenate([[0.0], np.hypot(*np.diff(xy, axis=0).T)]).tolist()
    found = (d_near <= NEAREST_PAD_M).tolist()
    s_near_list = s_near.tolist()
    s = [0.0] * len(xy)
    if start_s is not None:
        start = _scalar("start_s", start_s)
        s[0] = _project_in_window(route_xy, route_s, xy[0], start - TRACK_SLACK_M, start + TRACK_SLACK_M)
    elif found[0]:
        s[0] = s_near_list[0]
    else:
        s[0] = float(shapely.line_locate_point(route, shapely.Point(xy[0])))
    for t in range(1, len(xy)):
        margin = TRACK_SLACK_M + TRACK_STEP_FACTOR * step[t]
        if found[t] and abs(s_near_list[t] - s[t - 1]) <= margin:
            s[t] = s_near_list[t]
        else:
            s[t] = _project_in_window(route_xy, route_s, xy[t], s[t - 1] - margin, s[t - 1] + margin)
    return np.array(s)


def progress_along(route: LineString, xy: np.ndarray, start_s: float | None = None) -> float:
    """Metres of progress along ``route`` from the first to the last of the states ``xy``
    (T, 2): last minus first projection (NAVSIM ``_calculate_progress``; may be
    negative, EP clips it). Each state is projected near the previous one, so a route
    passing a place twice is followed in order; ``start_s``, the ego's arc length at the
    first state if known, resolves the first projection the same way."""
    if not isinstance(route, LineString) or route.is_empty or route.length <= 0:
        raise ValueError(f"route must be a LineString of positive length, got {route!r:.60}")
    pts = _float_array("xy", xy, 2)
    if pts.shape[1] != 2 or pts.shape[0] < 1:
        raise ValueError(f"xy must have shape (T, 2), got {pts.shape}")
    _finite("xy", pts)
    route_xy = shapely.get_coordinates(route)
    route_s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route_xy, axis=0).T))])
    s = _track_route(route, route_xy, route_s, pts, start_s)
    return float(s[-1] - s[0])


def ego_progress(progress_m: float, reference_progress_m: float,
                 min_reference_m: float = PROGRESS_THRESHOLD_M) -> float:
    """EP: ``progress_m / reference_progress_m`` clipped to [0, 1]; 1 when the reference
    is not over ``min_reference_m`` (NAVSIM: normalise only if the best progress > 5 m).

    In NAVSIM both progresses are weighted by the multipliers NC * DAC and the reference
    is the best over the reference proposals and the scored trajectory itself;
    :func:`score_pdm` passes them so.
    """
    progress = _scalar("progress_m", progress_m)
    reference = _scalar("reference_progress_m", reference_progress_m)
    threshold = _scalar("min_reference_m", min_reference_m)
    if reference <= threshold:
        return 1.0
    return float(np.clip(progress / reference, 0.0, 1.0))


def _savgol(y: np.ndarray, t: np.ndarray, window: int, polyorder: int, deriv: int) -> np.ndarray:
    """Savitzky-Golay value or derivative of y(t) at every sample (scipy ``savgol_filter``,
    ``mode="interp"``): a least-squares polynomial of ``polyorder`` over ``window``
    samples centred on each one, the first and last windows serving the edges.

    The window is cut to the series length and the order to the window (a fit needs more
    samples than its order, as NAVSIM's ``window_length = min(window, n)``); a derivative
    above the order is 0. Times enter exactly, so unevenly spaced samples are fitted too.
    """
    n = len(y)
    w = min(window, n)
    p = min(polyorder, w - 1)
    if deriv > p:
        return np.zeros(n)
    starts, which = np.unique(np.clip(np.arange(n) - w // 2, 0, n - w), return_inverse=True)
    idx = starts[:, None] + np.arange(w)  # (S, w): one fit per distinct window
    centre = t[starts + w // 2]  # (S,)
    scale = (t[-1] - t[0]) / (n - 1)  # keeps the normal equations well conditioned
    vander = ((t[idx] - centre[:, None]) / scale)[..., None] ** np.arange(p + 1)  # (S, w, p + 1)
    gram = np.swapaxes(vander, 1, 2) @ vander  # (S, p + 1, p + 1)
    coef = np.linalg.solve(gram, (np.swapaxes(vander, 1, 2) @ y[idx][..., None]))[..., 0]  # (S, p + 1)
    u = (t - centre[which]) / scale  # every sample in its window's coordinate
    k = np.arange(deriv, p + 1)
    # d^deriv/du^deriv of u^k is k! / (k - deriv)! u^(k - deriv)
    falling = np.array([math.perm(int(i), deriv) for i in k], dtype=np.float64)
    value = (coef[which][:, k] * falling * u[:, None] ** (k - deriv)).sum(axis=1)
    return value / scale**deriv


def comfort_signals(ego: EgoTrajectory) -> dict[str, np.ndarray]:
    """The six comfort signals (T,) NAVSIM bounds, from the simulated states.

    NAVSIM's states carry the simulator's accelerations; ours carry speed and heading,
    so the raw longitudinal acceleration is d(speed)/dt and the lateral one the
    centripetal ``speed x yaw rate`` (a kinematic bicycle does not slip), both taken
    with NAVSIM's yaw-rate fit. Then NAVSIM's windows (``pdm_comfort_metrics.py``):
    yaw rate and yaw acceleration from the unwrapped heading with a 5-sample window
    (order 2, resp. 3); longitudinal and lateral acceleration smoothed by an order-2 fit
    over the whole trajectory; the jerks are the whole-trajectory order-2 derivative of
    the acceleration (longitudinal, resp. magnitude) pre-smoothed over 7 samples (NAVSIM
    uses 8; an even scipy window evaluates its fit half a sample off centre, so the
    nearest odd window is used). Values rounded to 8 decimals, as NAVSIM does.
    """
    t, n = ego.time_s, ego.n_steps
    yaw = np.unwrap(ego.heading)
    yaw_rate = _savgol(yaw, t, 5, 2, 1)
    yaw_accel = _savgol(yaw, t, 5, 3, 2)
    a_lon = _savgol(ego.speed, t, 5, 2, 1)
    a_lat = ego.speed * yaw_rate
    a_mag = np.hypot(a_lon, a_lat)
    signals = {
        "lon_acceleration": _savgol(a_lon, t, n, 2, 0),
        "lat_acceleration": _savgol(a_lat, t, n, 2, 0),
        "jerk": _savgol(_savgol(a_mag, t, 7, 2, 0), t, n, 2, 1),
        "lon_jerk": _savgol(_savgol(a_lon, t, 7, 2, 0), t, n, 2, 1),
        "yaw_acceleration": yaw_accel,
        "yaw_rate": yaw_rate,
    }
    return {name: np.round(value, COMFORT_DECIMALS) for name, value in signals.items()}


def comfort_failures(ego: EgoTrajectory) -> tuple[str, ...]:
    """Names of the comfort signals that leave their bound (strict, as NAVSIM)."""
    sig = comfort_signals(ego)
    within = {
        "lon_acceleration": np.all((sig["lon_acceleration"] > MIN_LON_ACCEL)
                                   & (sig["lon_acceleration"] < MAX_LON_ACCEL)),
        "lat_acceleration": np.all(np.abs(sig["lat_acceleration"]) < MAX_ABS_LAT_ACCEL),
        "jerk": np.all(np.abs(sig["jerk"]) < MAX_ABS_JERK),
        "lon_jerk": np.all(np.abs(sig["lon_jerk"]) < MAX_ABS_LON_JERK),
        "yaw_acceleration": np.all(np.abs(sig["yaw_acceleration"]) < MAX_ABS_YAW_ACCEL),
        "yaw_rate": np.all(np.abs(sig["yaw_rate"]) < MAX_ABS_YAW_RATE),
    }
    return tuple(name for name, ok in within.items() if not ok)


def comfort(ego: EgoTrajectory) -> float:
    """C: 1 if every comfort signal stays within its bound over the trajectory, else 0."""
    return 0.0 if comfort_failures(ego) else 1.0


def pdm_score(nc: float, dac: float, ttc: float, ep: float, c: float) -> float:
    """PDMS = NC * DAC * (5 TTC + 5 EP + 2 C) / 12 (NAVSIM v1 ``_aggregate_scores``)."""
    nc, dac = _scalar("nc", nc, unit=True), _scalar("dac", dac, unit=True)
    ttc, ep, c = _scalar("ttc", ttc, unit=True), _scalar("ep", ep, unit=True), _scalar("c", c, unit=True)
    total = TTC_WEIGHT + PROGRESS_WEIGHT + COMFORT_WEIGHT
    weighted = (TTC_WEIGHT * ttc + PROGRESS_WEIGHT * ep + COMFORT_WEIGHT * c) / total
    return nc * dac * weighted


def _route_s(ego: EgoTrajectory, map_view: MapView, start_s: float | None) -> np.ndarray:
    return _track_route(map_view.route, map_view._route_xy, map_view._route_s, ego.xy, start_s)


def reference_progress(proposals: Sequence[EgoTrajectory], agents: AgentTracks, map_view: MapView,
                       start_s: float | None = None) -> float:
    """EP's normaliser from the reference planner's proposals: the best progress times
    NC * DAC (NAVSIM weights raw progress by the multipliers before taking the max);
    0 without proposals."""
    best = 0.0
    for proposal in proposals:
        multi, off_road = _ego_areas(proposal, map_view)
        if off_road.any():
            continue  # DAC 0
        s = _route_s(proposal, map_view, start_s)
        progress = float(s[-1] - s[0])
        if progress <= best:
            continue  # cannot beat the best whatever its NC: spare the collision check
        nc, _ = _no_at_fault_collision(proposal, agents, multi, off_road)
        best = max(best, progress * nc)
    return best


def score_pdm(ego: EgoTrajectory, agents: AgentTracks, map_view: MapView, reference_progress_m: float,
              start_s: float | None = None) -> PdmResult:
    """The PDM score of one simulated trajectory (NAVSIM v1, module docstring).

    ``reference_progress_m``: the best multiplier-weighted progress of the privileged
    reference planner's proposals (:func:`reference_progress`); the trajectory's own
    weighted progress joins that maximum, as NAVSIM scores both in one batch.
    ``start_s``: the ego's arc length along the route at the first state, if known.
    """
    reference = _scalar("reference_progress_m", reference_progress_m)
    multi, off_road = _ego_areas(ego, map_view)
    nc, events = _no_at_fault_collision(ego, agents, multi, off_road)
    dac = 0.0 if off_road.any() else 1.0
    s = _route_s(ego, map_view, start_s)
    progress = float(s[-1] - s[0])
    weighted = max(progress, 0.0) * nc * dac
    best = max(reference, weighted)
    # a trajectory that fails a multiplier has EP 0 in NAVSIM (its weighted progress is 0)
    ep = 0.0 if nc * dac == 0.0 else ego_progress(weighted, best)
    ttc_time = _ttc_violation(ego, agents, map_view, multi, off_road)
    ttc = 0.0 if ttc_time is not None else 1.0
    failed = comfort_failures(ego)
    c = 0.0 if failed else 1.0
    return PdmResult(nc=nc, dac=dac, ttc=ttc, ep=ep, comfort=c, pdms=pdm_score(nc, dac, ttc, ep, c),
                     progress_m=progress, reference_progress_m=best, collisions=tuple(events),
                     ttc_time_s=ttc_time, comfort_failed=failed)


# ---------------------------------------------------------------- driving score


def _collision_infractions(ego: EgoTrajectory, agents: AgentTracks, multi: np.ndarray,
                           off_road: np.ndarray) -> tuple[list[Infraction], list[Collision]]:
    events, _ = _contacts(ego, agents, multi, off_road)
    out: list[Infraction] = []
    last_counted: dict[int, float] = {}
    for ev in events:
        if not ev.at_fault:
            continue
        if ev.agent in last_counted and ev.time_s - last_counted[ev.agent] <= SAME_AGENT_WINDOW_S:
            continue  # CARLA: the same actor again within MAX_ID_TIME is the same collision
        last_counted[ev.agent] = ev.time_s
        out.append(Infraction(COLLISION_INFRACTION[ev.kind], ev.time_s, ev.xy, ev.agent, ev.step))
    return out, events


def _red_light_infractions(ego: EgoTrajectory, signals: Signals) -> list[Infraction]:
    n = ego.n_steps
    if signals.red.shape[0] < n:
        raise ValueError(f"Signals.red has {signals.red.shape[0]} steps, the ego trajectory {n}: "
                         "signals must cover every ego step")
    if not signals.stop_lines:
        return []
    path = shapely.linestrings(np.stack([ego.xy[:-1], ego.xy[1:]], axis=1))  # (T-1,) centre per step
    crossings = []  # (step the crossing ends at, line)
    for line_idx, line in enumerate(signals.stop_lines):
        crossed = np.nonzero(shapely.intersects(path, line))[0] + 1
        crossings.extend((int(t), line_idx) for t in crossed)
    crossings.sort()
    out: list[Infraction] = []
    last_line: int | None = None
    for t, line_idx in crossings:
        if not signals.red[t, line_idx]:
            continue
        if line_idx == last_line:
            continue  # RunningRedLightTest: the light just run is not run again
        last_line = line_idx
        out.append(Infraction("red_light", float(ego.time_s[t]), (float(ego.xy[t, 0]), float(ego.xy[t, 1])),
                              None, t, line_idx))
    return out


def infractions(ego: EgoTrajectory, agents: AgentTracks, map_view: MapView, signals: Signals) -> list[Infraction]:
    """Penalised events of an episode, in time order: at-fault collisions (one per
    contact with an agent) and red lights run (module docstring)."""
    multi, off_road = _ego_areas(ego, map_view)
    collisions, _ = _collision_infractions(ego, agents, multi, off_road)
    return sorted(collisions + _red_light_infractions(ego, signals), key=lambda i: (i.time_s, i.kind))


def _route_progress(ego: EgoTrajectory, map_view: MapView, route_length_m: float,
                    start_s: float | None) -> tuple[float, float, float, bool]:
    """(route completion, progress m, off-road progress m, completed) of an episode."""
    length = _scalar("route_length_m", route_length_m, positive=True)
    s = _route_s(ego, map_view, start_s)
    reached = np.maximum.accumulate(s)  # completion never goes back (CARLA's route index)
    gain = np.diff(reached)
    mid = (ego.xy[1:] + ego.xy[:-1]) / 2  # a step is off road if its centre path is halfway
    off = ~shapely.intersects_xy(map_view.drivable, mid[:, 0], mid[:, 1])
    progress = float(reached[-1] - s[0])
    off_road = float(gain[off].sum())
    end = map_view.route.interpolate(min(float(s[0]) + length, map_view.route.length))
    completed = (progress / length > ROUTE_COMPLETED_FRACTION
                 and math.dist(ego.xy[-1], (end.x, end.y)) < ROUTE_END_DISTANCE_M)
    driven = 1.0 if completed else min(progress / length, 1.0)
    return float(np.clip(driven - off_road / length, 0.0, 1.0)), progress, off_road, completed


def route_completion(ego: EgoTrajectory, map_view: MapView, route_length_m: float,
                     start_s: float | None = None) -> float:
    """Share of the route (``route_length_m`` from the first state on) driven, in
    [0, 1], the part driven with the footprint centre off the drivable area removed;
    1 (before that removal) once the route is completed (> 99 %, within 10 m of its end)."""
    return _route_progress(ego, map_view, route_length_m, start_s)[0]


def driving_score(route_completion: float, infractions: Sequence[Infraction]) -> float:
    """DS = route completion x product of the infractions' penalties (CARLA leaderboard 2.0)."""
    rc = _scalar("route_completion", route_completion, unit=True)
    return rc * _penalty(infractions)


def _penalty(found: Sequence[Infraction]) -> float:
    penalty = 1.0
    for i, infraction in enumerate(found):
        if infraction.kind not in PENALTIES:
            raise ValueError(f"infractions[{i}].kind must be one of {sorted(PENALTIES)}, got {infraction.kind!r}")
        penalty *= PENALTIES[infraction.kind]
    return penalty


def score_closed_loop(ego: EgoTrajectory, agents: AgentTracks, map_view: MapView, signals: Signals,
                      route_length_m: float, start_s: float | None = None) -> ClosedLoopResult:
    """The driving score of one closed-loop episode (Bench2Drive / CARLA leaderboard 2.0).

    ``route_length_m``: the length of the route the episode asks for, from the ego's
    first state; ``start_s``: the ego's arc length along ``map_view.route`` then.
    """
    multi, off_road_steps = _ego_areas(ego, map_view)
    collisions, events = _collision_infractions(ego, agents, multi, off_road_steps)
    found = sorted(collisions + _red_light_infractions(ego, signals), key=lambda i: (i.time_s, i.kind))
    rc, progress, off_road, completed = _route_progress(ego, map_view, route_length_m, start_s)
    penalty = _penalty(found)
    return ClosedLoopResult(
        route_completion=rc, infractions=tuple(found), penalty=penalty, driving_score=rc * penalty,
        success=completed and not found and off_road == 0.0, off_road_m=off_road, progress_m=progress,
        route_completed=completed, collisions=tuple(events),
    )
