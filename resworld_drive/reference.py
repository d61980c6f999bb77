"""The privileged reference planner: NAVSIM's PDM-Closed idea on the synthetic world.

PDM-Closed (Dauner et al., "Parting with Misconceptions about Learning-based Vehicle
Motion Planning", CoRL 2023; NAVSIM's ``PDMClosedPlanner``) follows the route's
centreline with the Intelligent Driver Model, makes a few proposals that differ in
target speed and lateral offset, simulates each with the same tracker and bicycle the
scored trajectories get, scores them against a forecast of the other agents, and picks
the best. Here:

* Centreline: the route (the path of the ego's box centre along lane centres), from
  the ego's projection onto it. Proposals: target speeds of 0.2 ... 1.0 of
  ``max_speed_mps`` (12 m/s, the fastest desired speed of the world's logged ego) at
  lateral offsets of -1, 0, +1 m (PDM-Closed's 5 x 3), plus a stop (braking at 5 m/s^2,
  the world's drivers' firm stop: the way out when every other proposal would hit
  something).
* Each proposal's longitudinal profile is IDM (the world's traffic parameters) along
  the offset path for the plan horizon at 10 Hz: its desired speed lowered before
  curves (lateral acceleration 2.5 m/s^2, as the world's drivers), its leader the
  nearest agent whose box overlaps the path's corridor ahead (moving on at its speed
  along the path), and a standing obstacle at a red stop line ahead that it can still
  stop for gently (5 m/s^2), at the next stop line while a vehicle crosses that
  junction and, before a left turn, while oncoming traffic is near: the world's
  drivers' signal and yield rules (``_stops``).
* Each proposal starts at the ego's own lateral offset from the route and eases onto
  its offset (smoothstep over 2 s at the current speed, at least 8 m), so that a
  replan never asks for a sideways jump.
* Agents are forecast at constant velocity along their heading (PDM-Closed's forecast);
  each proposal becomes six waypoints, is simulated with ``vehicle.simulate_plan`` and
  scored with ``scoring.score_pdm``; the chosen one is the one with the most route
  progress among those that are safe (NC * DAC = 1 and no contact at all while the
  ego moves: NAVSIM excuses a lateral contact inside a junction, a driver does not)
  and pass TTC, else among the safe ones, else by (NC * DAC, TTC, progress).

The same proposals, simulated from a logged start state and scored against the logged
agents, give PDM's EP normaliser (:func:`reference_progress_from`, NAVSIM's use of
PDM-Closed).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import LineString

from resworld.geometry import ego_xy_to_planning
from resworld_data.world.routes import ROUTE_STEP_M
from resworld_data.world.traffic import IdmParams

from . import scoring
from .scoring import AgentTracks, MapView
from .types import PLAN_HORIZON_S, PLAN_INTERVAL_S, PLAN_STEPS, EgoState, PlannerInput, PrivilegedView
from .vehicle import CONTROL_DT_S, TrackerParams, VehicleParams, box_centre, ego_trajectory, simulate_plan


ONCOMING_MOVING_MPS = 0.2
CROSSING_MOVING_MPS = 0.5  # a vehicle inside a junction slower than this is waiting, not crossing
CROSSING_RANGE_M = 25.0  # the world's drivers heed crossing traffic this far ahead
LEFT_TURN_TEST_M = 30.0  # a route turns left at a stop line if it heads 45 deg left this far past it


@dataclass(frozen=True)
class ReferenceParams:
    """Proposal set and driving limits of the reference planner (SI units)."""

    max_speed_mps: float = 12.0
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    lateral_offsets_m: tuple[float, ...] = (-1.0, 0.0, 1.0)
    with_stop: bool = True  # a proposal braking at IdmParams.stop_decel to a stop, the fallback when nothing is safe
    idm: IdmParams = field(default_factory=IdmParams)
    corridor_margin_m: float = 0.3  # added to the half widths when testing whether a box is on the path
    lookahead_m: float = 60.0
    offset_ramp_s: float = 2.0  # a proposal reaches its lateral offset after this long at the current speed
    offset_ramp_min_m: float = 8.0  # ... or this far, whichever is longer
    progress_tie_m: float = 0.5  # proposals this close to the best progress count as equal (smaller offset wins)
    agent_range_m: float = 60.0

    def __post_init__(self) -> None:
        if not self.max_speed_mps > 0:
            raise ValueError(f"ReferenceParams.max_speed_mps must be positive, got {self.max_speed_mps}")
        if not self.speed_fractions or any(not 0 < f <= 1 for f in self.speed_fractions):
            raise ValueError(f"ReferenceParams.speed_fractions must be in (0, 1], got {self.speed_fractions}")
        if not self.lateral_offsets_m:
            raise ValueError("ReferenceParams.lateral_offsets_m must not be empty")


@dataclass(frozen=True, eq=False)
class Proposal:
    """One proposal: its target speed and offset, the plan (6, 2) and its simulated states."""

    target_speed_mps: float
    offset_m: float
    plan: np.ndarray
    states: list[EgoState]


def _path_frame(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Headings (M,) and signed curvatures (M,) of a path sampled every ``ROUTE_STEP_M``."""
    grad = np.gradient(path, axis=0)
    heading = np.unwrap(np.arctan2(grad[:, 1], grad[:, 0]))
    kappa = np.gradient(heading) / ROUTE_STEP_M
    return heading, np.convolve(np.pad(kappa, 2, mode="edge"), np.ones(5) / 5.0, mode="valid")


def _interp(path: np.ndarray, s: np.ndarray) -> np.ndarray:
    f = np.clip(s / ROUTE_STEP_M, 0.0, len(path) - 1.000001)
    i = np.floor(f).astype(np.int64)
    w = (f - i)[..., None]
    return path[i] * (1 - w) + path[i + 1] * w


def _obstacles(view: PrivilegedView, path: np.ndarray, heading: np.ndarray, half_width: float,
               params: ReferenceParams) -> tuple[np.ndarray, np.ndarray]:
    """Arc length (from the path's start) of the rear of every box on the path's corridor
    ahead, and its speed along the path."""
    boxes, speed = view.agent_boxes, view.agent_speed
    near = np.nonzero(np.hypot(boxes[:, 0] - path[0, 0], boxes[:, 1] - path[0, 1]) < params.lookahead_m + 10.0)[0]
    if not len(near):
        return np.zeros(0), np.zeros(0)
    b = boxes[near]
    d = np.hypot(path[None, :, 0] - b[:, None, 0], path[None, :, 1] - b[:, None, 1])  # (A, M)
    k = np.argmin(d, axis=1)
    on = (k > 0) & (d[np.arange(len(b)), k] <= half_width + b[:, 3] / 2 + params.corridor_margin_m)
    b, k = b[on], k[on]
    dpsi = np.angle(np.exp(1j * (b[:, 4] - heading[k])))
    rear = k * ROUTE_STEP_M - b[:, 2] / 2 * np.abs(np.cos(dpsi)) - b[:, 3] / 2 * np.abs(np.sin(dpsi))
    return rear, np.maximum(speed[near][on] * np.cos(dpsi), 0.0)


def _line_crossings(path: np.ndarray, lines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length along ``path`` of its first crossing of each of ``lines`` (L, 2, 2) it crosses, and their indices."""
    track = LineString(path)
    s_out, idx = [], []
    for i, ends in enumerate(lines):
        hit = track.intersection(LineString(ends))
        if not hit.is_empty:
            s_out.append(min(track.project(p) for p in getattr(hit, "geoms", [hit])))
            idx.append(i)
    return np.array(s_out), np.array(idx, dtype=np.int64)


def _stops(view: PrivilegedView, path: np.ndarray, heading: np.ndarray, s_centre: float) -> np.ndarray:
    """Arc lengths along ``path`` of the stop lines the ego must stop at now.

    The world's drivers' rules: every red line; the next line, within
    ``CROSSING_RANGE_M``, while a vehicle crosses the junction beyond it (moving inside
    it more than 30 degrees off both our heading and the opposite one: whoever is inside
    has the right of way); the next line before a left turn while oncoming traffic is
    near (inside the junction, or moving with its front within ``5 v + 5`` m of its stop
    line; moving from 0.2 m/s, where the world's drivers wait for 1 m/s: a car pulling
    away from its stop line is already coming).
    """
    s_line, idx = _line_crossings(path, view.stop_lines)
    out = list(s_line[view.red[idx]]) if len(idx) else []
    ahead = s_line > s_centre
    if not ahead.any():
        return np.array(out)
    k = int(np.argmin(np.where(ahead, s_line, np.inf)))
    s_stop = float(s_line[k])
    arc = np.arange(len(path)) * ROUTE_STEP_M
    h_in = float(np.interp(s_stop, arc, heading))
    road_map = view.road_map
    mid = view.stop_lines[idx[k]].mean(axis=0)
    node = road_map.nodes[int(np.argmin(np.linalg.norm(road_map.nodes - mid, axis=1)))]
    boxes, speed = view.agent_boxes, view.agent_speed
    vehicle = view.agent_kind == 0
    rel = boxes[:, :2] - node
    inside = np.max(np.abs(rel), axis=1) < road_map.stop_line
    off = np.abs(np.angle(np.exp(1j * (boxes[:, 4] - h_in))))  # 0 = our way, pi = oncoming
    crossing = vehicle & inside & (speed > CROSSING_MOVING_MPS) & (off > np.pi / 6) & (off < np.pi * 5 / 6)
    if crossing.any() and s_stop - s_centre < CROSSING_RANGE_M:
        out.append(s_stop)
    h_out = float(np.interp(s_stop + LEFT_TURN_TEST_M, arc, heading))
    if h_out - h_in < np.pi / 4:  # not a left turn (headings are unwrapped along the path)
        return np.array(out)
    u = np.array([np.cos(h_in), np.sin(h_in)])
    along = rel @ u
    across = np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])
    facing = np.abs(off - np.pi) < 0.5
    to_stop = along - road_map.stop_line - boxes[:, 2] / 2
    near = (speed > ONCOMING_MOVING_MPS) & (along > 0) & (to_stop < 5.0 * speed + 5.0)
    oncoming = vehicle & facing & (across < road_map.road_half_width) & (inside | near)
    if oncoming.any():
        out.append(s_stop)
    return np.array(out)


def _idm_profile(v0_now: float, target: float, path_kappa: np.ndarray, obstacles: tuple[np.ndarray, np.ndarray],
                 stops: np.ndarray, s_centre: float, half_length: float, params: ReferenceParams) -> np.ndarray:
    """Arc lengths (S + 1,) travelled by the box centre at 0, dt, ... horizon along the path under IDM.

    ``obstacles`` and ``stops`` are arc lengths from the path's start, where the box
    centre is at ``s_centre``. A red line counts until the box centre reaches it (the
    scores' red-light rule follows the centre), so a front bumper that crept over it
    still brakes; it counts only if the ego can stop for it at ``stop_decel`` (the
    world's drivers' rule), measured from the front bumper.
    """
    front_m = s_centre + half_length
    p = params.idm
    dt = CONTROL_DT_S
    n = int(round(PLAN_HORIZON_S / dt))
    obs_s, obs_v = obstacles
    curve_speed = np.sqrt(p.max_lateral_accel / np.maximum(np.abs(path_kappa), 1e-4))
    ahead = np.arange(len(path_kappa)) * ROUTE_STEP_M
    stops = stops[(stops > s_centre) & (v0_now ** 2 <= 2.0 * p.stop_decel * np.maximum(stops - front_m, 0.0) + 1.0)]
    s, v = 0.0, v0_now
    out = [0.0]
    for k in range(n):
        t = k * dt
        i = min(int(s / ROUTE_STEP_M), len(curve_speed) - 1)
        allow = np.sqrt(curve_speed[i:] ** 2 + 2.0 * p.comfort_decel * np.maximum(ahead[i:] - s, 0.0)).min()
        desired = min(target, allow)
        gap, v_lead = np.inf, 0.0
        if len(obs_s):
            gaps = obs_s + obs_v * t - (s + front_m)  # my front bumper to each one's rear
            in_front = gaps > -half_length  # its rear is still ahead of my centre
            if in_front.any():
                j = int(np.argmin(np.where(in_front, gaps, np.inf)))
                gap, v_lead = float(gaps[j]), float(obs_v[j])
        if len(stops):
            stop_gap = float(stops.min() - (s + front_m)) + p.min_gap_m - 0.5  # the world's drivers' stop gap
            if stop_gap < gap:
                gap, v_lead = stop_gap, 0.0
        if desired <= 0:  # the stop proposal, the fallback when nothing else is safe: brake firmly
            acc = -p.stop_decel if v > 0 else 0.0
        else:
            free = 1.0 - (v / max(desired, 0.1)) ** p.exponent
            s_star = p.min_gap_m + v * p.headway_s + v * (v - v_lead) / (2.0 * np.sqrt(p.max_accel * p.comfort_decel))
            interaction = (max(s_star, 0.0) / max(gap, 0.1)) ** 2 if np.isfinite(gap) else 0.0
            acc = p.max_accel * (free - interaction)
        acc = float(np.clip(acc, -p.max_decel, p.max_accel))
        v_new = v + acc * dt
        ds = -0.5 * v * v / min(acc, -1e-9) if v_new < 0 else v * dt + 0.5 * acc * dt * dt
        s, v = s + max(ds, 0.0), max(v_new, 0.0)
        out.append(s)
    return np.array(out)


def make_proposals(view: PrivilegedView, params: ReferenceParams = ReferenceParams(),
                   vehicle: VehicleParams = VehicleParams(),
                   tracker: TrackerParams = TrackerParams()) -> list[Proposal]:
    """Every proposal from the privileged view, simulated from ``view.ego``."""
    ego = view.ego
    start = max(int(view.route_s / ROUTE_STEP_M), 0)
    stop = min(start + int((params.lookahead_m + 40.0) / ROUTE_STEP_M), len(view.route))
    base = view.route[start:stop]
    if len(base) < 3:
        raise ValueError(f"the route has {len(base)} points ahead of the ego, too few to plan along")
    heading, kappa = _path_frame(base)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    front = vehicle.length_m / 2
    centre_now = box_centre(ego, vehicle)
    # the ego's arc length on the local path (it may sit a little along the first segment)
    s_ego = float(np.clip(np.dot(centre_now - base[0], [np.cos(heading[0]), np.sin(heading[0])]), 0.0, None))
    keyframes = np.round(np.arange(1, PLAN_STEPS + 1) * PLAN_INTERVAL_S / CONTROL_DT_S).astype(int)
    targets = [f * params.max_speed_mps for f in params.speed_fractions]
    combos = [(t, o) for t in targets for o in params.lateral_offsets_m] + ([(0.0, 0.0)] if params.with_stop else [])
    paths: dict[float, tuple] = {}
    # the ego's own lateral offset from the route, from which every proposal eases onto its offset
    start_offset = float(np.dot(centre_now - base[0], normal[0]))
    arc = np.arange(len(base)) * ROUTE_STEP_M - s_ego
    ramp = np.clip(arc / max(params.offset_ramp_s * ego.speed, params.offset_ramp_min_m), 0.0, 1.0)
    ramp = ramp * ramp * (3.0 - 2.0 * ramp)  # smoothstep: no kink where the easing starts or ends
    proposals = []
    for target, offset in combos:
        if offset not in paths:  # the offset path and what stands on it, once per offset
            lateral = start_offset + (offset - start_offset) * ramp
            path = base + lateral[:, None] * normal
            paths[offset] = (path, _obstacles(view, path, heading, vehicle.width_m / 2, params),
                             _stops(view, path, heading, s_ego))
        path, obstacles, stops = paths[offset]
        s = s_ego + _idm_profile(ego.speed, target, kappa, obstacles, stops, s_ego, front, params)
        centre = _interp(path, s[keyframes])
        psi = np.interp(s[keyframes], np.arange(len(heading)) * ROUTE_STEP_M, heading)
        origin = centre - vehicle.centre_ahead_m * np.stack([np.cos(psi), np.sin(psi)], axis=1)
        d = origin - np.array([ego.x, ego.y])
        c, sn = np.cos(ego.heading), np.sin(ego.heading)
        local = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], axis=1)
        plan = ego_xy_to_planning(local)
        proposals.append(Proposal(target, offset, plan, simulate_plan(ego, plan, PLAN_HORIZON_S, vehicle, tracker)))
    return proposals


def forecast(view: PrivilegedView, steps: int, dt: float = CONTROL_DT_S, range_m: float = 60.0) -> AgentTracks:
    """The agents of the view moved on at constant velocity along their heading, ``steps`` steps."""
    boxes = view.agent_boxes
    t = (np.arange(steps) * dt)[:, None]
    out = np.repeat(boxes[None], steps, axis=0)
    out[..., 0] += t * view.agent_speed[None] * np.cos(boxes[None, :, 4])
    out[..., 1] += t * view.agent_speed[None] * np.sin(boxes[None, :, 4])
    near = np.hypot(boxes[:, 0] - view.ego.x, boxes[:, 1] - view.ego.y) <= range_m
    return AgentTracks(boxes=out, valid=np.repeat(near[None], steps, axis=0),
                       speed=np.repeat(view.agent_speed[None], steps, axis=0), kind=view.agent_kind)


def choose(proposals: list[Proposal], results: list[scoring.PdmResult], tie_m: float = 0.5) -> int:
    """Index of the chosen proposal (rule in the module docstring).

    The best class first (clean; else NC * DAC = 1; else by NC * DAC and TTC), then
    the most progress, where progress within ``tie_m`` of the best of the class counts
    as equal and the smaller lateral offset wins: the inside of a curve always projects
    a little further along the route, and without the tie the ego would cut corners.
    """
    def rank(i: int) -> tuple:
        r = results[i]
        clean = r.nc * r.dac
        # NAVSIM excuses a lateral contact inside a junction; the reference avoids every
        # contact that it could still avoid (one while it stands is not its doing)
        safe = clean == 1.0 and not any(c.collision_type != scoring.STOPPED_EGO for c in r.collisions)
        return (safe and r.ttc == 1.0, safe, clean, r.ttc)

    best_class = max(rank(i) for i in range(len(proposals)))
    members = [i for i in range(len(proposals)) if rank(i) == best_class]
    best = max(results[i].progress_m for i in members)
    near = [i for i in members if results[i].progress_m >= best - tie_m]
    return min(near, key=lambda i: (abs(proposals[i].offset_m), -results[i].progress_m, i))


class ReferencePlanner:
    """The ``reference`` row: PDM-Closed on the privileged view (a :class:`types.Planner`)."""

    name = "reference"
    privileged = True

    def __init__(self, params: ReferenceParams = ReferenceParams(), vehicle: VehicleParams = VehicleParams(),
                 tracker: TrackerParams = TrackerParams()) -> None:
        self.params = params
        self.vehicle = vehicle
        self.tracker = tracker

    def start(self, episode_id: str) -> None:
        """Nothing carries over between replanning steps: each plan reads only the view."""

    def plan(self, inp: PlannerInput) -> np.ndarray:
        view = inp.privileged
        if view is None:
            raise ValueError("the reference planner needs PlannerInput.privileged (set by the episode runner)")
        proposals = make_proposals(view, self.params, self.vehicle, self.tracker)
        agents = forecast(view, len(proposals[0].states), range_m=self.params.agent_range_m)
        results = [scoring.score_pdm(ego_trajectory(p.states, self.vehicle), agents, view.map_view, 0.0, view.route_s)
                   for p in proposals]
        return proposals[choose(proposals, results, self.params.progress_tie_m)].plan.copy()

    def finish(self) -> None:
        """Nothing to release."""


def reference_progress_from(view: PrivilegedView, agents: AgentTracks, map_view: MapView,
                            params: ReferenceParams = ReferenceParams(), vehicle: VehicleParams = VehicleParams(),
                            tracker: TrackerParams = TrackerParams()) -> float:
    """EP's normaliser from a start state: the best NC * DAC-weighted progress of the proposals
    simulated from ``view.ego`` and scored against ``agents`` (the logged ones in PDM)."""
    proposals = make_proposals(view, params, vehicle, tracker)
    return scoring.reference_progress([ego_trajectory(p.states, vehicle) for p in proposals], agents, map_view,
                                      view.route_s)
