"""The synthetic world as a closed-loop simulator sees it: route, map, signals, agents.

From one ``resworld_data.world.Scene`` and an :class:`EpisodeSpec`:

* **Route**: a stretch of the scene's logged ego route (``scene.fleet.routes[0]``, the
  path of the ego's box centre along lane centres), from where the logged ego's box
  centre is at the episode's start tick, ``route_length_m`` long (175 m by default,
  150 ... 200 m allowed). If that end falls in an intersection (within 5 m of a stop
  line or of a connector's end) it moves to 5 m past the connector when that keeps the
  route within 200 m, else to 5 m before the stop line: a route ends on a road.
* **Command** at each replanning step: the released +-2 m rule
  (``resworld.geometry.command_from_lateral``) applied to where the route puts the ego
  3 s ahead at its current speed: the ego origin (rear axle) of a box centred on the
  route ``3 s x speed`` past the ego's projection onto the route, in the planning frame
  of the simulated ego. This is the world's ground-truth command with the logged
  future replaced by the route at constant speed: it reads the route, never a log.
* **Map** (:class:`scoring.MapView`): the drivable area as the union of one polygon per
  road, built from the same centreline and half width the surface raster is painted
  from (road, markings and parking shoulder; junctions are covered by the roads' square
  end caps), so it agrees with ``RoadMap.is_drivable`` to the raster's 0.1 m cells;
  lanes as one polygon per lane and direction between the stop lines (junction
  interiors belong to no lane); junctions as the square within the stop lines of each
  node (the roads meet there straight and at right angles); the route as a LineString.
* **Signals** (:class:`scoring.Signals`): a stop line across the two lanes of every
  approach to every node, red wherever ``TrafficLights.is_green`` is False for that
  approach's axis, on the signal clock the traffic ran with (warm-up included).
* **Agents** in two modes (``MODES``): ``non-reactive`` replays the logged traffic
  (NAVSIM's non-reactive simulation: the logged vehicles do not see the simulated
  ego); ``reactive`` steps the world's own IDM traffic (``traffic.accelerations``) from
  the logged state at the start tick with the simulated ego among the obstacles at
  its true pose and at its progress along its route, so followers brake for it and
  left-turners yield to it; signals keep their plan. Parked cars (vehicles, kind 0,
  at rest), buildings (static objects, kind 2: what a car leaving the road hits) and
  pedestrians (kind 1, closed form in time) are the same in both modes. Agent order:
  moving vehicles (fleet 1 ...), parked cars, pedestrians, buildings.
* **Scenario events** (``WorldConfig.events``, e.g. ``WorldConfig.dynamic()``): the
  event vehicles are moving vehicles, the crossing pedestrians pedestrians (kind 1,
  after the sidewalk ones). In both modes every event starts when it did in the
  logged run (a pull-out stands until then, a cut-in changes lane then, a hard brake
  brakes then) and the crossing pedestrians walk as logged; in the reactive mode the
  IDM traffic stops for them (``traffic.accelerations``' walkers) and the rest of
  its motion reacts to the simulated ego as above.

Times: episode time 0 is the start tick; the world runs at 12 Hz ticks and is read at
any time by integrating a tick's IDM acceleration over the fraction of the tick, which
is exactly how the traffic itself is integrated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from resworld.geometry import command_from_lateral, ego_xy_to_planning
from resworld_data.world import TICK_RATE_HZ, Boxes, RoadMap, Scene, WorldConfig
from resworld_data.world.population import STYLE_VEHICLE
from resworld_data.world.roads import TURN_STRAIGHT
from resworld_data.world.routes import ROUTE_STEP_M
from resworld_data.world.traffic import accelerations, ballistic

from .scoring import KIND_PEDESTRIAN, KIND_STATIC, KIND_VEHICLE, AgentTracks, MapView, Signals
from .types import PLAN_HORIZON_S, EgoState
from .vehicle import VehicleParams, box_centre

MODES: tuple[str, ...] = ("non-reactive", "reactive")
ROUTE_LENGTH_RANGE_M = (150.0, 200.0)
ROUTE_END_CLEARANCE_M = 5.0  # how far a route's end keeps from a stop line or a connector's end
ROUTE_LOOKAHEAD_M = 60.0  # of the logged route past the episode's end, for planners looking ahead
COMMAND_LOOKAHEAD_S = 3.0  # the released rule reads the position 3 s ahead
STOP_SPEED_MPS = 1.0  # the logged ego "stops" below this speed
AGENT_RANGE_M = 60.0  # agents farther than this from the ego are invalid in AgentTracks


@dataclass(frozen=True)
class EpisodeSpec:
    """One closed-loop episode: a seeded scene, where its route starts, how long it is.

    Args:
        seed: the scene's seed (``Scene.generate``).
        start_tick: the scene tick (12 Hz) the episode starts at; the route starts
            where the logged ego is then.
        route_length_m: nominal route length, within ``ROUTE_LENGTH_RANGE_M``.
        timeout_s: the episode ends after this long whatever happens; the scene is
            generated long enough for it plus a plan's horizon.
        world: the world configuration.
    """

    seed: int | tuple[int, ...]
    start_tick: int = 0
    route_length_m: float = 175.0
    timeout_s: float = 60.0
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self) -> None:
        lo, hi = ROUTE_LENGTH_RANGE_M
        if not lo <= self.route_length_m <= hi:
            raise ValueError(f"EpisodeSpec.route_length_m must be in [{lo}, {hi}] m, got {self.route_length_m}")
        if self.start_tick < 0:
            raise ValueError(f"EpisodeSpec.start_tick must be >= 0, got {self.start_tick}")
        if not self.timeout_s > 0:
            raise ValueError(f"EpisodeSpec.timeout_s must be positive, got {self.timeout_s}")

    @property
    def episode_id(self) -> str:
        seed = self.seed if isinstance(self.seed, int) else "-".join(str(x) for x in self.seed)
        return f"ep-{seed}-t{self.start_tick}"

    @property
    def scene_duration_s(self) -> float:
        """Scene length that covers the timeout and one plan horizon past it."""
        return self.start_tick / TICK_RATE_HZ + self.timeout_s + PLAN_HORIZON_S + 1.0

    def scene(self) -> Scene:
        return Scene.generate(self.seed, self.world, duration_s=self.scene_duration_s)


@dataclass(frozen=True, eq=False)
class EpisodeRoute:
    """The episode's route: box-centre path points every 0.5 m and its turns.

    ``xy`` (M, 2) world points, ``heading`` (M,), ``s_start`` / ``s_end`` the arc lengths
    on the logged ego route it was cut from, ``turns`` (E,) the turn codes
    (``roads.TURN_*``) of the intersections it crosses, ``stop_s`` (E,) their stop lines'
    arc length from the route start; ``extended`` (M', 2) the same points followed by
    ``ROUTE_LOOKAHEAD_M`` more of the logged route, for planners that look past the end.
    """

    xy: np.ndarray
    heading: np.ndarray
    extended: np.ndarray
    s_start: float
    s_end: float
    turns: np.ndarray
    stop_s: np.ndarray

    @property
    def length(self) -> float:
        return self.s_end - self.s_start

    def point_at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Position (..., 2) and heading (...) at arc lengths ``s`` from the route start (clamped)."""
        f = np.clip(np.asarray(s, dtype=np.float64) / ROUTE_STEP_M, 0.0, len(self.xy) - 1.000001)
        i = np.floor(f).astype(np.int64)
        w = f - i
        return (self.xy[i] * (1 - w)[..., None] + self.xy[i + 1] * w[..., None],
                self.heading[i] * (1 - w) + self.heading[i + 1] * w)

    def project(self, xy: np.ndarray, s_guess: float | None = None, window_m: float = 25.0) -> float:
        """Arc length from the route start of the point of the route nearest ``xy`` (``project_onto``)."""
        return project_onto(self.xy, xy, s_guess, window_m)


def project_onto(path: np.ndarray, xy: np.ndarray, s_guess: float | None = None, window_m: float = 25.0) -> float:
    """Arc length of the point nearest ``xy`` (2,) on a path sampled every ``ROUTE_STEP_M`` (M, 2).

    With ``s_guess`` only the path within ``window_m`` of it is searched, so that a
    path passing near itself does not make the ego jump along it.
    """
    lo, hi = 0, len(path) - 1
    if s_guess is not None:
        lo = min(max(int((s_guess - window_m) / ROUTE_STEP_M), 0), len(path) - 2)
        hi = max(min(int((s_guess + window_m) / ROUTE_STEP_M) + 1, len(path) - 1), lo + 1)
    a, b = path[lo:hi], path[lo + 1:hi + 1]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", np.asarray(xy) - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12),
                0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - xy, axis=1)
    k = int(np.argmin(d))
    return (lo + k + float(t[k])) * ROUTE_STEP_M


def cut_route(scene: Scene, spec: EpisodeSpec) -> EpisodeRoute:
    """The episode's stretch of the logged ego route (rule in the module docstring)."""
    route = scene.fleet.routes[0]
    s0 = float(scene.log.s[spec.start_tick, 0])
    lo, hi = ROUTE_LENGTH_RANGE_M
    s_end = s0 + spec.route_length_m
    c = ROUTE_END_CLEARANCE_M
    for stop, exit_ in zip(route.event_s_stop, route.event_s_exit):
        if stop - c <= s_end <= exit_ + c:
            s_end = exit_ + c if exit_ + c <= s0 + hi else stop - c
            break
    if not lo <= s_end - s0 <= hi:
        raise ValueError(f"no route of {lo}-{hi} m ending on a road from tick {spec.start_tick} of {scene.scene_id}")
    if s_end > route.length:
        raise ValueError(f"the logged ego route of {scene.scene_id} ends {s_end - route.length:.1f} m short")
    s = s0 + ROUTE_STEP_M * np.arange(int(round((s_end - s0) / ROUTE_STEP_M)) + 1)  # evenly spaced
    s_end = float(s[-1])
    xy, heading = route.pose_at(s)
    tail = np.arange(s[-1] + ROUTE_STEP_M, min(s_end + ROUTE_LOOKAHEAD_M, route.length), ROUTE_STEP_M)
    extended = np.concatenate([xy, route.pose_at(tail)[0]])
    on = (route.event_s_stop >= s0) & (route.event_s_stop < s_end)
    return EpisodeRoute(xy, heading, extended, s0, float(s_end), route.event_turn[on].copy(),
                        route.event_s_stop[on] - s0)


# --------------------------------------------------------------------------- map and signals


def road_polygons(road_map: RoadMap, step_m: float = 1.0) -> list[Polygon]:
    """One polygon per road: the cells the raster paints road (``dist <= road_half_width``).

    The raster measures the half width along the cross axis scaled by the slope
    (``|c - c(u)| cos``), so the boundary at along coordinate ``u`` is
    ``c(u) +- half_width * sqrt(1 + c'(u)^2)``; the ends are square caps half a road
    width past each node, which is what covers the junctions.
    """
    hw = road_map.road_half_width
    polygons = []
    for e in road_map.edges:
        n = max(int(np.ceil((e.u1 - e.u0 + 2 * hw) / step_m)) + 1, 2)
        u = np.linspace(e.u0 - hw, e.u1 + hw, n)
        c, dc = e.cross(u)
        half = hw * np.sqrt(1.0 + dc * dc)
        along = np.concatenate([u, u[::-1]])
        cross = np.concatenate([c + half, (c - half)[::-1]])
        pts = np.stack([along, cross], axis=1) if e.axis == 0 else np.stack([cross, along], axis=1)
        polygons.append(Polygon(pts))
    return polygons


def lane_polygons(road_map: RoadMap, step_m: float = 1.0) -> list[Polygon]:
    """One polygon per lane (2 per direction) of every road, from stop line to stop line."""
    lw = road_map.lane_width
    polygons = []
    for e in road_map.edges:
        ua, ub = e.u0 + road_map.stop_line, e.u1 - road_map.stop_line
        u = np.linspace(ua, ub, max(int(np.ceil((ub - ua) / step_m)) + 1, 2))
        for direction in (1, -1):
            for lane in (0, 1):
                inner = e.point(u, np.full(u.shape, -direction * lw * lane))
                outer = e.point(u, np.full(u.shape, -direction * lw * (lane + 1)))
                polygons.append(Polygon(np.concatenate([inner, outer[::-1]])))
    return polygons


def junction_polygons(road_map: RoadMap) -> list[Polygon]:
    """One square per node, ``stop_line`` metres each way from its centre (where lanes end)."""
    h = road_map.stop_line
    return [shapely.box(x - h, y - h, x + h, y + h) for x, y in road_map.nodes]


def stop_lines(road_map: RoadMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every approach's stop line: end points (L, 2, 2), node (L,), signal axis (L,).

    The line spans both lanes of the approach (centreline to edge line) where the
    lanes end, ``stop_line`` metres from the node; a vehicle arriving there crosses it.
    """
    lw = road_map.lane_width
    ends, nodes, axes = [], [], []
    for e in road_map.edges:
        for direction in (1, -1):
            u = e.u1 - road_map.stop_line if direction > 0 else e.u0 + road_map.stop_line
            uu = np.array([u, u])
            ends.append(e.point(uu, np.array([0.0, -direction * 2 * lw])))
            nodes.append(e.nodes_of(direction)[1])
            axes.append(e.axis)
    return np.array(ends), np.array(nodes, dtype=np.int64), np.array(axes, dtype=np.int64)


# --------------------------------------------------------------------------- agents


class Traffic:
    """Agents over time in one of ``MODES``; read them after ``advance``.

    Times are seconds since ``start_tick`` (the episode's start tick, or a PDM start's).

    ``advance(t, ego_before, ego_now)`` brings the world to episode time ``t`` given the
    simulated ego at the previous and the current control step (the reactive traffic
    sees the ego at each of its 12 Hz ticks where the ego was then, interpolated
    between the two; the non-reactive one ignores it). ``agents(t)`` then gives every
    agent's box (A, 5) ``[x, y, length, width, heading]`` (world frame, box centre) and
    speed (A,) at any ``t`` up to the last advance.
    """

    def __init__(self, scene: Scene, start_tick: int, mode: str, vehicle: VehicleParams = VehicleParams()) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
        if scene.lights is None:
            raise ValueError(f"{scene.scene_id} carries no signal plan (build it with Scene.generate)")
        self.scene = scene
        self.mode = mode
        self.vehicle = vehicle
        self.start_tick = start_tick
        self.warmup_ticks = int(round(scene.config.warmup_s * TICK_RATE_HZ))
        self._parked = (scene.parked.centre, scene.parked.heading, scene.parked.size[:, 0])
        n_moving = len(scene.fleet.routes) - 1
        self.events = scene.events
        crossing_size = np.zeros((0, 3)) if self.events is None else self.events.plan.crossings.size
        self.kind = np.concatenate([np.full(n_moving + len(scene.parked), KIND_VEHICLE),
                                    np.full(len(scene.pedestrians.speed) + len(crossing_size), KIND_PEDESTRIAN),
                                    np.full(len(scene.buildings), KIND_STATIC)]).astype(np.int8)
        self.size = np.concatenate([scene.fleet.size[1:, :2], scene.parked.size[:, :2], scene.pedestrians.size[:, :2],
                                    crossing_size[:, :2], scene.buildings.size[:, :2]])
        # per 12 Hz tick from the start: arc length, speed, IDM acceleration of the moving fleet (vehicle 0 = ego)
        log = scene.log
        self._s: list[np.ndarray] = [log.s[start_tick].copy()]
        self._v: list[np.ndarray] = [log.v[start_tick].copy()]
        self._a: list[np.ndarray] = []
        if mode == "non-reactive":
            self._s, self._v, self._a = list(log.s[start_tick:]), list(log.v[start_tick:]), list(log.a[start_tick:])
        self._ego_route_s = float(scene.log.s[start_tick, 0])

    # ------------------------------------------------------------------ time

    def signal_time(self, t: float | np.ndarray) -> np.ndarray:
        """Seconds on the signal clock at episode time ``t``."""
        return (self.warmup_ticks + self.start_tick) / TICK_RATE_HZ + np.asarray(t, dtype=np.float64)

    @property
    def num_ticks(self) -> int:
        """Ticks from the start whose acceleration is known."""
        return len(self._a)

    def advance(self, t: float, ego_before: EgoState, ego_now: EgoState, dt: float) -> None:
        """Make ``agents`` answerable up to episode time ``t`` (``ego_before`` is the ego at ``t - dt``)."""
        if self.mode == "non-reactive":
            return
        fleet = self.scene.fleet
        while self.num_ticks / TICK_RATE_HZ <= t + 1e-9:
            k = self.num_ticks
            tick_t = k / TICK_RATE_HZ
            w = 0.0 if dt <= 0 else float(np.clip((t - tick_t) / dt, 0.0, 1.0))
            ego = _interpolate(ego_before, ego_now, w)
            s, v = self._s[k].copy(), self._v[k].copy()
            centre = box_centre(ego, self.vehicle)
            self._ego_route_s = project_onto(fleet.routes[0].xy, centre, self._ego_route_s)
            s[0], v[0] = self._ego_route_s, ego.speed
            if self.events is None:
                pos, head = fleet.pose(s)
                offset, walkers = None, None
            else:
                tick = min(self.start_tick + k, self.scene.num_ticks - 1)
                pos, head = self.events.pose(fleet, s, v, self.start_tick + k)
                offset, walkers = self.events.offset(len(s), self.start_tick + k), self.events.walkers(tick)
            pos[0], head[0] = centre, ego.heading
            acc = accelerations(fleet, self.scene.lights, self._parked, s, v, float(self.signal_time(tick_t)),
                                pose=(pos, head), offset=offset, walkers=walkers)
            if self.events is not None:
                acc = self.events.control(fleet, self.start_tick + k, s, v, acc)
            self._a.append(acc)
            s_next, v_next = ballistic(s, v, acc, 1.0 / TICK_RATE_HZ)
            self._s.append(s_next)
            self._v.append(v_next)

    # ------------------------------------------------------------------ reading

    def _fleet_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Arc lengths and speeds (N,) of the moving fleet at episode time ``t``."""
        f = t * TICK_RATE_HZ
        k = int(np.floor(f + 1e-9))
        if not 0 <= k < self.num_ticks:
            raise IndexError(f"episode time {t:.3f} s is outside the simulated world ({self.num_ticks} ticks)")
        return ballistic(self._s[k], self._v[k], self._a[k], max(f - k, 0.0) / TICK_RATE_HZ)

    def agents(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (A, 5) and speeds (A,) of every agent at episode time ``t`` (module order:
        moving vehicles, parked cars, pedestrians, buildings)."""
        scene = self.scene
        s, v = self._fleet_at(t)
        xy, heading = self._fleet_pose(s, v, t)
        ped_xy, ped_heading = scene.pedestrians.trajectories(scene.road_map, np.atleast_1d(self.signal_time(t)))
        c_xy, c_heading, c_speed = self._crossings(t)
        centres = np.concatenate([xy[1:], scene.parked.centre, ped_xy[0], c_xy, scene.buildings.centre])
        headings = np.concatenate([heading[1:], scene.parked.heading, ped_heading[0], c_heading,
                                   scene.buildings.heading])
        speed = np.concatenate([v[1:], np.zeros(len(scene.parked)), np.abs(scene.pedestrians.speed), c_speed,
                                np.zeros(len(scene.buildings))])
        return np.concatenate([centres, self.size, headings[:, None]], axis=1), speed

    def _fleet_pose(self, s: np.ndarray, v: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self.events is None:
            return self.scene.fleet.pose(s)
        return self.events.pose(self.scene.fleet, s, v, self.start_tick + t * TICK_RATE_HZ)

    def _crossings(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (Q, 2), headings (Q,) and speeds (Q,) of the crossing pedestrians at ``t``."""
        if self.events is None:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
        crossings = self.events.plan.crossings
        tick = self.start_tick + t * TICK_RATE_HZ
        k = np.floor(tick)
        walked = self.events.progress(k + 1) - self.events.progress(k)  # metres in the tick around t
        return crossings.xy(self.events.progress(tick)), crossings.heading, np.abs(walked) * TICK_RATE_HZ

    def render_boxes(self, t: float) -> Boxes:
        """Every box the cameras see at ``t`` (buildings, parked, moving vehicles but the ego, pedestrians)."""
        scene = self.scene
        s, v = self._fleet_at(t)
        xy, heading = self._fleet_pose(s, v, t)
        moving = Boxes(xy[1:], heading[1:], scene.fleet.size[1:], scene.fleet_colours[1:],
                       np.full(len(heading) - 1, STYLE_VEHICLE, dtype=np.int8))
        ped_xy, ped_heading = scene.pedestrians.trajectories(scene.road_map, np.atleast_1d(self.signal_time(t)))
        parts = [scene.buildings, scene.parked, moving, scene.pedestrians.boxes(ped_xy[0], ped_heading[0])]
        if self.events is not None:
            parts.append(self.events.crossing_boxes(self.start_tick + t * TICK_RATE_HZ))
        return Boxes.concat(parts)


def _interpolate(a: EgoState, b: EgoState, w: float) -> EgoState:
    """The ego ``w`` of the way from ``b`` back to ``a`` (w = 0: b, w = 1: a)."""
    dh = float(np.angle(np.exp(1j * (a.heading - b.heading))))
    return EgoState(x=b.x + w * (a.x - b.x), y=b.y + w * (a.y - b.y), heading=b.heading + w * dh,
                    speed=b.speed + w * (a.speed - b.speed), steering=b.steering, accel=b.accel, yaw_rate=b.yaw_rate)


# --------------------------------------------------------------------------- the episode's world


class EpisodeWorld:
    """Everything static about one episode: scene, route, map, stop lines; and its traffic.

    Build with ``EpisodeWorld.build(spec)`` (generates the scene) or from a scene.
    """

    def __init__(self, scene: Scene, spec: EpisodeSpec, vehicle: VehicleParams = VehicleParams()) -> None:
        self.scene = scene
        self.spec = spec
        self.vehicle = vehicle
        self.route = cut_route(scene, spec)
        self._map: MapView | None = None
        self.stop_line_ends, self.stop_line_node, self.stop_line_axis = stop_lines(scene.road_map)

    @classmethod
    def build(cls, spec: EpisodeSpec, vehicle: VehicleParams = VehicleParams()) -> "EpisodeWorld":
        return cls(spec.scene(), spec, vehicle)

    @property
    def episode_id(self) -> str:
        return self.spec.episode_id

    def map_view(self) -> MapView:
        """Drivable area, lanes and route (built once per world)."""
        if self._map is None:
            road_map = self.scene.road_map
            drivable = shapely.unary_union(road_polygons(road_map))
            self._map = MapView(drivable=drivable, lanes=lane_polygons(road_map), route=LineString(self.route.xy),
                                intersections=junction_polygons(road_map))
        return self._map

    def traffic(self, mode: str) -> Traffic:
        return Traffic(self.scene, self.spec.start_tick, mode, self.vehicle)

    def traffic_from(self, tick: int) -> Traffic:
        """The logged traffic from a scene tick (the PDM start states)."""
        return Traffic(self.scene, tick, "non-reactive", self.vehicle)

    def start_state(self, tick: int | None = None) -> EgoState:
        """The logged ego at a scene tick (the episode's start tick by default) as a bicycle state."""
        tick = self.spec.start_tick if tick is None else tick
        pose = self.scene.ego_to_global(tick)
        status = self.scene.ego_status(tick)
        return EgoState(x=float(pose[0, 3]), y=float(pose[1, 3]), heading=float(np.arctan2(pose[1, 0], pose[0, 0])),
                        speed=float(status[6]), accel=float(status[0]), yaw_rate=float(status[5]),
                        steering=float(np.arctan(self.vehicle.wheelbase_m * status[5] / max(status[6], 0.1))
                                       if status[6] > 0.1 else 0.0))

    def red(self, signal_time: np.ndarray) -> np.ndarray:
        """(T, L) whether each stop line's signal is red at signal-clock times (T,)."""
        lights = self.scene.lights
        t = np.asarray(signal_time, dtype=np.float64)[:, None]
        return ~lights.is_green(self.stop_line_node[None, :], self.stop_line_axis[None, :], t)

    def signals(self, signal_time: np.ndarray) -> Signals:
        return Signals(stop_lines=[LineString(e) for e in self.stop_line_ends], red=self.red(signal_time))

    def command(self, state: EgoState, route_s: float) -> int:
        """The driving command from the route ahead (rule in the module docstring)."""
        ahead, heading = self.route.point_at(route_s + COMMAND_LOOKAHEAD_S * state.speed)
        origin = ahead - self.vehicle.centre_ahead_m * np.array([np.cos(heading), np.sin(heading)])
        c, s = np.cos(state.heading), np.sin(state.heading)
        d = origin - np.array([state.x, state.y])
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])  # ego frame
        return command_from_lateral(float(ego_xy_to_planning(local)[0]))

    def has_turn(self) -> bool:
        """The route turns left or right at an intersection."""
        return bool(np.any(self.route.turns != TURN_STRAIGHT))

    def has_stop(self) -> bool:
        """The logged ego comes (nearly) to rest before it reaches the route's end."""
        log = self.scene.log
        k0 = self.spec.start_tick
        on = log.s[k0:, 0] <= self.route.s_end
        return bool(np.any(log.v[k0:, 0][on] < STOP_SPEED_MPS))

    def is_trivial(self) -> bool:
        """Trivially straight (NAVSIM drops such scenes from navtest): no turn and no stop."""
        return not (self.has_turn() or self.has_stop())


def agent_tracks(boxes: np.ndarray, speed: np.ndarray, kind: np.ndarray, ego_xy: np.ndarray,
                 range_m: float = AGENT_RANGE_M) -> AgentTracks:
    """AgentTracks from per-step boxes (T, A, 5) and speeds (T, A), valid within ``range_m`` of the ego (T, 2)."""
    dist = np.linalg.norm(boxes[:, :, :2] - ego_xy[:, None, :], axis=2)
    return AgentTracks(boxes=boxes, valid=dist <= range_m, speed=speed, kind=kind)


def episode_counts(worlds: list[EpisodeWorld]) -> dict[str, int]:
    """How many episodes turn, stop, do both, and are trivially straight."""
    turn = [w.has_turn() for w in worlds]
    stop = [w.has_stop() for w in worlds]
    return {
        "episodes": len(worlds),
        "with_turn": int(sum(turn)),
        "with_stop": int(sum(stop)),
        "with_turn_and_stop": int(sum(a and b for a, b in zip(turn, stop))),
        "trivial": int(sum(not (a or b) for a, b in zip(turn, stop))),
    }
