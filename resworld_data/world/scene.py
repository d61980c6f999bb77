"""A scene: one seeded world, its traffic run, and the frames the rig sees.

``Scene.generate(seed)`` builds the road map, buildings, parked vehicles, traffic
lights, pedestrians and a fleet of moving vehicles whose vehicle 0 is the ego, then
runs the traffic for ``warmup_s + duration_s`` on a fixed 12 Hz clock. Frames are
rendered on demand at any tick: ``rate="keyframe"`` gives one every 0.5 s (ticks 0, 6,
12, ...), ``rate="12hz"`` every tick of the same run, so both streams show the same
scene. Neither the output rate nor the scene's length draws or steps anything
differently: each purpose has its own random stream (each route's turns one of its
own), and routes reach beyond what anyone drives, so a shorter scene is the start of
a longer one, tick for tick.

With ``WorldConfig.events`` (``WorldConfig.dynamic()``) the run also plays scenario
events (``events.py``): crossing pedestrians, pull-outs, cut-ins, hard-braking
leaders. Their vehicles join the fleet after the others and their pedestrians come
after the sidewalk ones, so a world without events has the agents it always had.

Ground truth per frame follows the released planner's conventions
(``resworld.geometry``): the future is 6 steps of 0.5 s as per-step offsets in the
planning frame (x right, y forward) of the current ego, the command comes from it by
the released rule, and agent boxes for the collision metric are given at the same
future steps in the same frame.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from resworld.geometry import can_bus_row, command_from_future, ego_xy_to_planning, rigid_inverse

from . import events as scenario
from .camera import CameraRig
from .config import FUTURE_STEPS, TICK_RATE_HZ, TICKS_PER_KEYFRAME, RenderConfig, WorldConfig, ticks_per_frame
from .population import (
    AGENT_PEDESTRIAN,
    AGENT_VEHICLE,
    STYLE_VEHICLE,
    Boxes,
    Pedestrians,
    place_buildings,
    place_parked,
    sample_vehicle_colours,
    sample_vehicle_sizes,
)
from .render import Renderer, default_sun
from .roads import RoadMap, wrap_angle
from .routes import Route, build_route
from .traffic import Fleet, IdmParams, TrafficLights, TrafficLog, simulate

# Ego body (the collision metric's ego rectangle) and where its centre sits relative to
# the ego frame origin (rear axle, on the ground).
EGO_SIZE_M = (4.084, 1.85, 1.56)
EGO_CENTRE_AHEAD_M = 1.4
AGENT_RANGE_M = 50.0  # agents within this square (planning frame) get boxes
SPAWN_CLEARANCE_M = 12.0
# Route points past where a vehicle looks ahead that still differ with the route's
# length (end-point gradient and curvature smoothing); kept out of everyone's reach.
ROUTE_TAIL_M = 10.0
ROUTE_STREAM = 7  # spawn-key slot of the per-route streams, after the 7 named streams
EVENT_ROUTE_EXTRA_M = 200.0  # the ego's route reaches this much further when event vehicles drive it


@dataclass(frozen=True, eq=False)
class Frame:
    """Everything the model, the service and the metrics need for one frame.

    Shapes use N cameras (rig order), H x W pixels, A agents (those within
    ``AGENT_RANGE_M`` of the ego at this frame, in a fixed per-scene id order).
    Frames: ego = x forward, y left, z up; planning = x right, y forward; metres.
    """

    scene_id: str
    index: int  # position in the stream at the chosen rate
    timestamp: float  # seconds since the scene start
    tick: int  # 1/12 s ticks since the scene start
    is_keyframe: bool  # tick is a multiple of 6 (a 2 Hz keyframe)
    camera_names: tuple[str, ...]
    images: np.ndarray  # (N, H, W, 3) uint8 RGB
    depth: np.ndarray  # (N, H, W) float32, metres along camera z, 0 = sky
    intrinsics: np.ndarray  # (N, 3, 3) float32, pixels, for the image as rendered
    cam_to_ego: np.ndarray  # (N, 4, 4) float64, OpenCV camera -> ego
    post_rot: np.ndarray  # (N, 3, 3) float32, identity
    post_tran: np.ndarray  # (N, 3) float32, zeros
    ego_to_global: np.ndarray  # (4, 4) float64
    ego_status: np.ndarray  # (9,) float64: accel xyz (m/s^2), rotation rate xyz (rad/s), velocity xyz (m/s), ego axes
    can_bus_row: np.ndarray  # (18,) float64, resworld.geometry.can_bus_row
    command: int  # 0 right, 1 left, 2 straight (from gt_future)
    gt_future: np.ndarray  # (6, 2) float64 per-step offsets, planning frame of this ego; 0 where invalid
    gt_future_valid: np.ndarray  # (6,) bool, False past the scene end
    agent_boxes: np.ndarray  # (6, A, 5) float64 [x, y, length, width, heading] per future step, planning frame
    agent_valid: np.ndarray  # (6, A) bool
    agent_class: np.ndarray  # (A,) int8: 0 vehicle, 1 pedestrian
    agent_ids: np.ndarray  # (A,) int32, stable within the scene
    agent_boxes_now: np.ndarray  # (A, 5) float64, the same boxes at this frame's time
    agent_velocity: np.ndarray  # (A, 2) float64, m/s in the planning frame of this ego, at this frame's time


class Scene:
    """A generated world and its traffic log; renders frames on demand.

    Build with ``Scene.generate``. The constructor takes the already generated parts.
    """

    def __init__(self, scene_id: str, config: WorldConfig, road_map: RoadMap, buildings: Boxes, parked: Boxes,
                 fleet: Fleet, fleet_colours: np.ndarray, log: TrafficLog, pedestrians: Pedestrians,
                 ped_xy: np.ndarray, ped_heading: np.ndarray, sun: np.ndarray,
                 lights: TrafficLights | None = None, events: "scenario.ScenarioEvents | None" = None) -> None:
        self.scene_id = scene_id
        self.config = config
        self.road_map = road_map
        self.buildings = buildings
        self.parked = parked
        self.fleet = fleet
        self.fleet_colours = fleet_colours
        self.log = log
        self.pedestrians = pedestrians
        self._ped_xy, self._ped_heading = ped_xy, ped_heading  # (T, P, 2), (T, P)
        self.sun = sun
        self.lights = lights  # the signal plan the traffic ran with (None for a scene built without one)
        # scenario events (``WorldConfig.events``): event vehicles are fleet members after
        # the others, crossing pedestrians agents after the sidewalk ones; None: no events
        self.events = events
        self.num_ticks = log.s.shape[0]
        n_moving = len(fleet.routes) - 1
        n_crossing = 0 if events is None else len(events.plan.crossings)
        self.agent_class = np.concatenate([
            np.full(n_moving + len(parked), AGENT_VEHICLE),
            np.full(len(pedestrians.speed) + n_crossing, AGENT_PEDESTRIAN),
        ]).astype(np.int8)
        sizes = [fleet.size[1:], parked.size, pedestrians.size]
        if events is not None:
            sizes.append(events.plan.crossings.size)
        self.agent_size = np.concatenate(sizes)  # (A, 3)
        self._renderers: dict[RenderConfig, Renderer] = {}

    # ------------------------------------------------------------------ building

    @classmethod
    def generate(cls, seed: int | Sequence[int], config: WorldConfig | None = None, duration_s: float = 20.0,
                 scene_id: str | None = None) -> "Scene":
        """Generate a world and run its traffic for ``duration_s`` seconds (after warm-up).

        Args:
            seed: an int or a sequence of ints (e.g. ``(dataset_seed, scene_index)``),
                fed to ``numpy.random.SeedSequence``; equal seeds give equal scenes.
            config: world configuration (defaults to ``WorldConfig()``).
            duration_s: scene length; ticks run 0 .. round(duration_s * 12). A longer
                scene is the same world run longer: its first ticks equal a shorter one's.
        """
        config = config or WorldConfig()
        entropy = [int(seed)] if np.isscalar(seed) else [int(x) for x in seed]
        root = np.random.SeedSequence(entropy)
        streams = [np.random.default_rng(s) for s in root.spawn(7)]
        r_map, r_build, r_park, r_light, r_fleet, r_ped, r_sun = streams
        road_map = RoadMap(config, r_map)
        buildings = place_buildings(road_map, r_build, config.building_fill)
        parked = place_parked(road_map, r_park, config.num_parked)
        lights = TrafficLights.generate(len(road_map.nodes), r_light, config)

        scene_ticks = int(round(duration_s * TICK_RATE_HZ)) + 1
        warmup_ticks = int(round(config.warmup_s * TICK_RATE_HZ))
        horizon_s = config.warmup_s + duration_s + 1.0
        params = IdmParams()
        events = None
        if config.events.enabled:
            # event vehicles drive the ego's route ahead of it: the ego's route reaches further
            # (as far as the events are placed whatever the scene's length, so that a
            # shorter scene places the same events)
            fleet, s0, v0, colours = _spawn_fleet(
                road_map, root, r_fleet, config, params, horizon_s, ego_extra_m=EVENT_ROUTE_EXTRA_M,
                ego_horizon_s=max(horizon_s, config.warmup_s + config.events.horizon_s + 1.0))
            fleet, colours, log, events = scenario.simulate(fleet, lights, road_map, parked, colours, s0, v0,
                                                            warmup_ticks, scene_ticks, root, config, params)
        else:
            fleet, s0, v0, colours = _spawn_fleet(road_map, root, r_fleet, config, params, horizon_s)
            park = (parked.centre, parked.heading, parked.size[:, 0])
            log = simulate(fleet, lights, park, s0, v0, warmup_ticks, scene_ticks)
        # the world is the same for every duration only while no vehicle sees its route's end
        left = fleet.route_length - fleet.size[:, 0] / 2 - log.s.max(axis=0)
        assert np.all(left > params.lookahead_m + ROUTE_TAIL_M), f"a route is too short for the scene: {left.min():.1f} m left"

        pedestrians = Pedestrians.generate(road_map, r_ped, config)
        times = (warmup_ticks + np.arange(scene_ticks)) / TICK_RATE_HZ
        ped_xy, ped_heading = pedestrians.trajectories(road_map, times)
        sun = default_sun(r_sun.uniform(0.0, 2 * np.pi), r_sun.uniform(0.6, 1.1))
        name = scene_id if scene_id is not None else "scene-" + "-".join(str(x) for x in entropy)
        return cls(name, config, road_map, buildings, parked, fleet, colours, log, pedestrians,
                   ped_xy, ped_heading, sun, lights, events)

    # ------------------------------------------------------------------ state

    @property
    def duration_s(self) -> float:
        return (self.num_ticks - 1) / TICK_RATE_HZ

    def frame_ticks(self, rate: str = "keyframe") -> np.ndarray:
        """Ticks of the frames of a stream at ``rate`` ("keyframe" or "12hz")."""
        return np.arange(0, self.num_ticks, ticks_per_frame(rate))

    def num_frames(self, rate: str = "keyframe") -> int:
        return len(self.frame_ticks(rate))

    def ego_to_global(self, tick: int) -> np.ndarray:
        """4x4 ego pose (rear axle on the ground, x forward) at ``tick``."""
        xy, heading = self._fleet_pose(tick)
        c, s = np.cos(heading[0]), np.sin(heading[0])
        pose = np.eye(4)
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[:2, 3] = xy[0] - EGO_CENTRE_AHEAD_M * np.array([c, s])
        return pose

    def ego_status(self, tick: int) -> np.ndarray:
        """(9,) accel xyz, rotation rate xyz, velocity xyz in ego axes (no gravity in accel)."""
        v = float(self.log.v[tick, 0])
        a = float(self.log.a[tick, 0])
        route = self.fleet.routes[0]
        f = self.log.s[tick, 0] / 0.5
        kappa = float(np.interp(f, np.arange(len(route.curvature)), route.curvature))
        yaw_rate = v * kappa
        return np.array([a, v * yaw_rate, 0.0, 0.0, 0.0, yaw_rate, v, 0.0, 0.0])

    def agent_poses(self, tick: int) -> tuple[np.ndarray, np.ndarray]:
        """Global centre xy (A, 2) and heading (A,) of every agent (ego excluded) at ``tick``."""
        xy, heading = self._fleet_pose(tick)
        parts_xy = [xy[1:], self.parked.centre, self._ped_xy[tick]]
        parts_heading = [heading[1:], self.parked.heading, self._ped_heading[tick]]
        if self.events is not None:
            crossings = self.events.plan.crossings
            parts_xy.append(crossings.xy(self.events.log.progress[tick]))
            parts_heading.append(crossings.heading)
        return np.concatenate(parts_xy), np.concatenate(parts_heading)

    def boxes_at(self, tick: int) -> Boxes:
        """Every box to render at ``tick``: buildings, parked and moving vehicles, pedestrians."""
        xy, heading = self._fleet_pose(tick)
        moving = Boxes(xy[1:], heading[1:], self.fleet.size[1:], self.fleet_colours[1:],
                       np.full(len(heading) - 1, STYLE_VEHICLE, dtype=np.int8))
        peds = self.pedestrians.boxes(self._ped_xy[tick], self._ped_heading[tick])
        parts = [self.buildings, self.parked, moving, peds]
        if self.events is not None:
            parts.append(self.events.crossing_boxes(tick))
        return Boxes.concat(parts)

    def _fleet_pose(self, tick: int) -> tuple[np.ndarray, np.ndarray]:
        if not 0 <= tick < self.num_ticks:
            raise IndexError(f"tick {tick} outside the scene (0..{self.num_ticks - 1})")
        if self.events is not None:
            return self.events.pose(self.fleet, self.log.s[tick], self.log.v[tick], tick)
        return self.fleet.pose(self.log.s[tick])

    def agent_velocities(self, tick: int) -> np.ndarray:
        """Global velocity (A, 2) of every agent at ``tick``: the central difference of
        its positions one tick either side (one-sided at the scene's ends)."""
        lo, hi = max(tick - 1, 0), min(tick + 1, self.num_ticks - 1)
        if hi == lo:
            return np.zeros((len(self.agent_class), 2))
        return (self.agent_poses(hi)[0] - self.agent_poses(lo)[0]) * (TICK_RATE_HZ / (hi - lo))

    # ------------------------------------------------------------------ frames

    def renderer(self, render: RenderConfig) -> Renderer:
        """The (cached) renderer of this world for one render configuration."""
        if render not in self._renderers:
            rig = CameraRig(render.height, render.width, render.cameras)
            self._renderers[render] = Renderer(rig, self.road_map, render, self.sun)
        return self._renderers[render]

    def frame(self, index: int, rate: str = "keyframe", render: RenderConfig | None = None) -> Frame:
        """Frame ``index`` of the stream at ``rate``, rendered with ``render``."""
        ticks = self.frame_ticks(rate)
        if not 0 <= index < len(ticks):
            raise IndexError(f"frame {index} outside the scene (0..{len(ticks) - 1} at {rate})")
        return self.frame_at_tick(int(ticks[index]), index=index, render=render)

    def frames(self, rate: str = "keyframe", render: RenderConfig | None = None) -> Iterator[Frame]:
        """All frames of the stream at ``rate``, in time order."""
        for i in range(self.num_frames(rate)):
            yield self.frame(i, rate, render)

    def frame_at_tick(self, tick: int, index: int | None = None, render: RenderConfig | None = None) -> Frame:
        """Render the rig and assemble the ground truth at one simulation tick."""
        renderer = self.renderer(render or RenderConfig())
        rig = renderer.rig
        pose = self.ego_to_global(tick)
        images, depth = renderer.render(pose, self.boxes_at(tick))
        status = self.ego_status(tick)
        future, valid, boxes, box_valid, now, ids = self.ground_truth(tick)
        rotation = rigid_inverse(pose)[:2, :2]
        velocity = ego_xy_to_planning(self.agent_velocities(tick)[ids] @ rotation.T)
        return Frame(
            scene_id=self.scene_id,
            index=tick if index is None else index,
            timestamp=tick / TICK_RATE_HZ,
            tick=tick,
            is_keyframe=tick % TICKS_PER_KEYFRAME == 0,
            camera_names=rig.names,
            images=images,
            depth=depth,
            intrinsics=rig.intrinsics.copy(),
            cam_to_ego=rig.cam_to_ego.copy(),
            post_rot=rig.post_rot.copy(),
            post_tran=rig.post_tran.copy(),
            ego_to_global=pose,
            ego_status=status,
            can_bus_row=can_bus_row(pose, status),
            command=command_from_future(future),
            gt_future=future,
            gt_future_valid=valid,
            agent_boxes=boxes,
            agent_valid=box_valid,
            agent_class=self.agent_class[ids],
            agent_ids=ids.astype(np.int32),
            agent_boxes_now=now,
            agent_velocity=velocity,
        )

    def ground_truth(self, tick: int) -> tuple[np.ndarray, ...]:
        """Future offsets (6, 2), their validity (6,), agent boxes (6, A, 5), validity (6, A),
        current boxes (A, 5) and agent ids (A,) in the planning frame of the ego at ``tick``."""
        pose = self.ego_to_global(tick)
        to_ego = rigid_inverse(pose)
        ego_yaw = np.arctan2(pose[1, 0], pose[0, 0])
        steps = tick + TICKS_PER_KEYFRAME * np.arange(1, FUTURE_STEPS + 1)
        valid = steps < self.num_ticks

        positions = np.zeros((FUTURE_STEPS, 2))
        for k in np.nonzero(valid)[0]:
            rel = to_ego @ self.ego_to_global(int(steps[k]))
            positions[k] = ego_xy_to_planning(rel[:2, 3])
        prev = np.concatenate([np.zeros((1, 2)), positions[:-1]])
        future = np.where(valid[:, None], positions - prev, 0.0)

        def to_planning(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
            local = (xy - pose[:2, 3]) @ to_ego[:2, :2].T
            return np.concatenate([ego_xy_to_planning(local), wrap_angle(heading - ego_yaw + np.pi / 2)[:, None]],
                                  axis=1)

        xy, heading = self.agent_poses(tick)
        now_all = to_planning(xy, heading)
        ids = np.nonzero(np.all(np.abs(now_all[:, :2]) < AGENT_RANGE_M, axis=1))[0]
        dims = self.agent_size[ids, :2]
        now = np.concatenate([now_all[ids, :2], dims, now_all[ids, 2:]], axis=1)
        boxes = np.zeros((FUTURE_STEPS, len(ids), 5))
        for k in np.nonzero(valid)[0]:
            fxy, fheading = self.agent_poses(int(steps[k]))
            p = to_planning(fxy[ids], fheading[ids])
            boxes[k] = np.concatenate([p[:, :2], dims, p[:, 2:]], axis=1)
        box_valid = np.repeat(valid[:, None], len(ids), axis=1)
        return future, valid, boxes, box_valid, now, ids


def scene_occurrences(scene: Scene) -> list["scenario.Occurrence"]:
    """The scenario events that happened in a scene (none without ``WorldConfig.events``)."""
    if scene.events is None:
        return []
    return scenario.occurrences(scene.events, len(scene.fleet.routes), len(scene.parked),
                                len(scene.pedestrians.speed), scene.num_ticks)


def _spawn_fleet(road_map: RoadMap, root: np.random.SeedSequence, rng: np.random.Generator, config: WorldConfig,
                 params: IdmParams, horizon_s: float, ego_extra_m: float = 0.0,
                 ego_horizon_s: float | None = None) -> tuple[Fleet, np.ndarray, np.ndarray, np.ndarray]:
    """Ego (vehicle 0) and moving vehicles on random lanes, apart from each other.

    Placement (lane, start, speed) draws a fixed number of values per vehicle and
    attempt from ``rng``; each route's turns come from a stream of its own
    (``_route_rng``) and routes are prefix-stable, so a longer ``horizon_s`` only
    extends routes beyond where anyone drives: the world does not depend on the
    scene's length.
    """
    n = 1 + config.num_vehicles
    sizes = sample_vehicle_sizes(rng, n)
    sizes[0] = EGO_SIZE_M
    colours = sample_vehicle_colours(rng, n)
    desired = np.concatenate([rng.uniform(*config.ego_speed_mps, 1), rng.uniform(*config.vehicle_speed_mps, n - 1)])
    v_start = rng.uniform(0.3, 1.0, n)
    routes, s_init, positions = [], [], []
    for k in range(n):
        # a bound on the distance driven (IDM never exceeds the desired speed by more than
        # one tick of acceleration) plus what the vehicle looks ahead
        h = ego_horizon_s if k == 0 and ego_horizon_s is not None else horizon_s
        reach = (desired[k] + 1.0) * h + params.lookahead_m + ROUTE_TAIL_M + sizes[k, 0]
        if k == 0:
            reach += ego_extra_m
        for attempt in range(30):
            edge = int(rng.integers(len(road_map.edges)))
            direction = 1 if rng.random() < 0.5 else -1
            lane = int(rng.integers(2))
            where = rng.random()
            route = _build_route(road_map, root, k, attempt, edge, direction, lane, reach)
            first_stop = float(route.event_s_stop[0])
            s = where * max(first_stop - 25.0, 1.0)
            if route.length < s + reach:
                route = _build_route(road_map, root, k, attempt, edge, direction, lane, s + reach)
            xy, _ = route.pose_at(np.array(s))
            if all(np.linalg.norm(xy - p) > SPAWN_CLEARANCE_M for p in positions):
                break
        routes.append(route)
        s_init.append(s)
        positions.append(xy)
    fleet = Fleet(routes, sizes, desired, params)
    return fleet, np.array(s_init), desired * v_start, colours


def _route_rng(root: np.random.SeedSequence, vehicle: int, attempt: int) -> np.random.Generator:
    """The turn draws of one vehicle's route, independent of every other draw."""
    key = root.spawn_key + (ROUTE_STREAM, vehicle, attempt)
    return np.random.default_rng(np.random.SeedSequence(root.entropy, spawn_key=key))


def _build_route(road_map: RoadMap, root: np.random.SeedSequence, vehicle: int, attempt: int, edge: int,
                 direction: int, lane: int, min_length_m: float) -> Route:
    """``build_route`` from the vehicle's own stream, through at least one intersection.

    The same stream with a larger ``min_length_m`` gives the same route, extended.
    """
    while True:
        route = build_route(road_map, _route_rng(root, vehicle, attempt), edge, direction, lane, min_length_m)
        if len(route.event_s_stop):
            return route
        min_length_m = route.length + 50.0
