"""Scenario events: what makes the ego's future depend on how others move.

Opt-in through ``WorldConfig.events`` (``EventConfig``; all rates 0 by default, and a
world without events never reaches this module). With ``WorldConfig.dynamic()``:

* **crossing pedestrians**: at a crosswalk on the ego's route (``crosswalk_p`` of them)
  or mid-block (jaywalking, ``jaywalk_per_km`` of route between junctions), a
  pedestrian waits on the sidewalk and starts to cross when the ego, at its speed
  then, would reach the crossing about when the pedestrian steps into its lane
  (``crossing_lead_s``). It walks the straight line across the road and waits while
  a vehicle covers its next step. Every vehicle stops for it (``traffic.accelerations``
  ``walkers``: its position now and 1, 2, 3 s on along its walk, so a pedestrian about
  to enter the lane counts too);
* **pull-outs** (``pull_out_per_km``): a vehicle stands in the parking shoulder ahead
  of the ego (in its outer lane) and pulls into the lane when the ego is
  ``pull_out_lead_s`` away;
* **cut-ins** (``cut_in_per_min``, at Poisson times): a vehicle drives the next lane
  ahead of the ego, keeping station to it at a gap that shrinks to ``cut_in_gap_m`` by
  its time; then (or when the ego closes in, or before the straight stretch ends) it
  changes into the ego's lane and drives a little slower than the ego wants to;
* **hard braking** (``hard_brake_per_min`` of following a moving leader): the ego's
  leader brakes at 4.5-7 m/s^2 for 1-2.2 s.

Event vehicles drive the ego's own route (they join the fleet after it) at a lateral
offset that eases to 0 (smoothstep) once they start; pedestrians are agents of their
own after the sidewalk ones. Placement happens when the warm-up ends, from the ego's
state then and its route, for the first ``horizon_s`` seconds of route, so a longer
scene is the same world (the placement never depends on the scene's length). Each
event kind draws from its own stream (spawn key ``(8, kind)`` under the scene's seed,
next to the per-route streams at slot 7) a fixed number of values per candidate or per
tick. The run records when each event started (``EventLog``); the closed-loop
simulator replays those times (``resworld_drive/world.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import TICK_RATE_HZ, EventConfig, WorldConfig
from .population import STYLE_PEDESTRIAN, Boxes, sample_vehicle_colours, sample_vehicle_sizes
from .roads import HEADING_ANGLES, TURN_LEFT, TURN_RIGHT, RoadMap
from .routes import ROUTE_STEP_M
from .traffic import Fleet, IdmParams, TrafficLights, TrafficLog, accelerations, ballistic

EVENT_CROSSWALK, EVENT_JAYWALK, EVENT_PULL_OUT, EVENT_CUT_IN, EVENT_HARD_BRAKE = range(5)
EVENT_NAMES = ("crosswalk_crossing", "jaywalking", "pull_out", "cut_in", "hard_brake")
EVENT_STREAM = 8  # spawn-key slot of the event streams (slot 7 holds the routes')
# High-visibility shirt of crossing pedestrians: no vehicle paint, building or ground is magenta.
CROSSING_COLOUR = np.array([232, 36, 196], dtype=np.uint8)
CURB_STEP_M = 0.8  # a waiting pedestrian stands this far behind the curb
WALK_LOOKAHEAD_S = (0.0, 1.0, 2.0, 3.0)  # the walk points vehicles stop for
MID_BLOCK_M = 12.0  # jaywalking, pull-outs and cut-ins keep this far from a stop line
LEADER_RANGE_M = 35.0  # a hard brake needs a leader this close
LEADER_MOVING_MPS = 4.0
PLACE_CLEARANCE_M = 9.0  # an event vehicle is placed this far from any other vehicle
CUT_IN_MIN_SPEED_MPS = 3.0  # a cut-in keeping station to the ego slows no further


@dataclass(frozen=True)
class Crossings:
    """Crossing pedestrians (Q of them): a straight walk from ``start`` to ``end`` (global xy)."""

    kind: np.ndarray  # (Q,) EVENT_CROSSWALK or EVENT_JAYWALK
    start: np.ndarray  # (Q, 2)
    end: np.ndarray  # (Q, 2)
    speed: np.ndarray  # (Q,) m/s
    route_s: np.ndarray  # (Q,) ego-route arc length where the walk crosses the ego's path
    to_lane_m: np.ndarray  # (Q,) walk from the start to the ego's lane
    lead_s: np.ndarray  # (Q,)
    size: np.ndarray  # (Q, 3)

    def __len__(self) -> int:
        return len(self.speed)

    @property
    def length(self) -> np.ndarray:
        return np.linalg.norm(self.end - self.start, axis=1)

    def xy(self, progress: np.ndarray) -> np.ndarray:
        """Positions (..., Q, 2) at walked distances ``progress`` (..., Q)."""
        unit = (self.end - self.start) / np.maximum(self.length, 1e-9)[:, None]
        return self.start + np.asarray(progress)[..., None] * unit

    @property
    def heading(self) -> np.ndarray:
        d = self.end - self.start
        return np.arctan2(d[:, 1], d[:, 0])

    def boxes(self, progress: np.ndarray) -> Boxes:
        q = len(self)
        return Boxes(self.xy(progress), self.heading, self.size, np.tile(CROSSING_COLOUR, (q, 1)),
                     np.full(q, STYLE_PEDESTRIAN, dtype=np.int8))


@dataclass(frozen=True)
class EventPlan:
    """Where the events are: pedestrians, and the event vehicles (fleet ``first_vehicle`` on)."""

    crossings: Crossings
    first_vehicle: int  # fleet index of the first event vehicle
    vehicle_kind: np.ndarray  # (V,) EVENT_PULL_OUT or EVENT_CUT_IN
    offset0: np.ndarray  # (V,) metres left of the ego route before the event
    duration_s: np.ndarray  # (V,) offset ramp
    lead_s: np.ndarray  # (V,) pull-out: ego's time to it; cut-in: unused (0)
    gap_m: np.ndarray  # (V,) cut-in: bumper gap that starts it; pull-out: unused (0)
    force_s: np.ndarray  # (V,) route arc length at which a cut-in starts anyway (inf for pull-outs)
    hold_tick: np.ndarray  # (V,) cut-in: scene tick it is due; pull-out: -1
    hold_gap_m: np.ndarray  # (V,) cut-in: bumper gap ahead of the ego when placed
    # what each rate applied to: crosswalks considered, km of route eligible for
    # jaywalking and for pull-outs, minutes of scene for cut-ins (keys: EVENT_NAMES)
    exposure: dict[str, float]


@dataclass(frozen=True)
class EventLog:
    """When the events happened in a run, per scene tick (T ticks, fleet of N).

    ``vehicle_start`` / ``crossing_start``: scene tick each event vehicle / pedestrian
    started (-1: never); ``brake``: (B, 4) [vehicle, first tick, last tick, decel] of
    each hard brake; ``progress`` (T, Q) metres walked; ``ego_bound`` (T,) the
    ``traffic.BOUND_*`` term limiting the ego and ``ego_leader`` (T,) whom it followed
    (fleet index, N + parked index, or -1).
    """

    vehicle_start: np.ndarray
    crossing_start: np.ndarray
    brake: np.ndarray
    progress: np.ndarray
    ego_bound: np.ndarray
    ego_leader: np.ndarray
    brake_exposure_ticks: int = 0  # ticks the ego followed a leader a hard brake could start from


@dataclass(frozen=True)
class ScenarioEvents:
    """An event plan and the run that played it; answers offsets, holds and brakes at any tick."""

    plan: EventPlan
    log: EventLog

    def offset(self, num_vehicles: int, tick: float) -> np.ndarray:
        """(N,) lateral offsets of the fleet at a (fractional) scene tick."""
        return _offsets(self.plan, self.log.vehicle_start, num_vehicles, tick)[0]

    def pose(self, fleet: Fleet, s: np.ndarray, v: np.ndarray, tick: float) -> tuple[np.ndarray, np.ndarray]:
        """Fleet centres (N, 2) and headings (N,) at a tick: the route pose shifted by the
        offsets, the heading turned by the sideways motion."""
        offset, rate = _offsets(self.plan, self.log.vehicle_start, len(fleet.routes), tick)
        xy, heading = fleet.pose(s, offset)
        return xy, heading + np.clip(np.arctan2(rate, np.maximum(v, 1.0)), -0.6, 0.6)

    def control(self, fleet: Fleet, tick: int, s: np.ndarray, v: np.ndarray, acc: np.ndarray) -> np.ndarray:
        """The fleet's accelerations at a scene tick with the events' overrides: pull-outs
        stand until they start, cut-ins keep station to the ego, hard brakes brake."""
        return _override(self.plan, self.log.vehicle_start, self.log.brake, fleet, tick, s, v, acc)

    def progress(self, tick: float) -> np.ndarray:
        """(Q,) metres walked by each crossing pedestrian at a (fractional) scene tick."""
        p = self.log.progress
        k = int(np.clip(np.floor(tick), 0, len(p) - 1))
        k1 = min(k + 1, len(p) - 1)
        w = float(np.clip(tick - k, 0.0, 1.0))
        return p[k] * (1 - w) + p[k1] * w

    def walkers(self, tick: int) -> tuple[np.ndarray, np.ndarray]:
        """Pedestrians on the road at a scene tick, as ``traffic.accelerations`` takes them."""
        return _walkers(self.plan.crossings, self.log.crossing_start, self.log.progress[tick], tick)

    def crossing_boxes(self, tick: float) -> Boxes:
        return self.plan.crossings.boxes(self.progress(tick))


# --------------------------------------------------------------------------- per-tick rules


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _offsets(plan: EventPlan, start: np.ndarray, n: int, tick: float) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (N,) and their rate of change (N,) in m/s at a fractional tick."""
    offset, rate = np.zeros(n), np.zeros(n)
    if not len(plan.offset0):
        return offset, rate
    ticks = plan.duration_s * TICK_RATE_HZ
    x = np.where(start >= 0, (tick - start) / ticks, 0.0)
    inside = (start >= 0) & (x > 0) & (x < 1)
    xc = np.clip(x, 0.0, 1.0)
    idx = plan.first_vehicle + np.arange(len(plan.offset0))
    offset[idx] = plan.offset0 * (1 - _smoothstep(x))
    rate[idx] = np.where(inside, -plan.offset0 * 6 * xc * (1 - xc) / plan.duration_s, 0.0)
    return offset, rate


def _station_gap(plan: EventPlan, tick: int) -> np.ndarray:
    """(V,) the bumper gap ahead of the ego a waiting cut-in keeps at ``tick``."""
    x = np.clip(tick / np.maximum(plan.hold_tick, 1), 0.0, 1.0)
    return plan.gap_m + (plan.hold_gap_m - plan.gap_m) * (1.0 - x)


def _gaps(plan: EventPlan, fleet: Fleet, s: np.ndarray) -> np.ndarray:
    """(V,) bumper gap of each event vehicle ahead of the ego, along the ego's route."""
    idx = plan.first_vehicle + np.arange(len(plan.vehicle_kind))
    return s[idx] - fleet.size[idx, 0] / 2 - s[0] - fleet.size[0, 0] / 2


def _override(plan: EventPlan, start: np.ndarray, brake: np.ndarray, fleet: Fleet, tick: int, s: np.ndarray,
              v: np.ndarray, acc: np.ndarray) -> np.ndarray:
    acc = acc.copy()
    idx = plan.first_vehicle + np.arange(len(plan.vehicle_kind))
    waiting = (start < 0) | (start > tick)
    held = idx[(plan.vehicle_kind == EVENT_PULL_OUT) & waiting]
    acc[held] = 0.0  # a pull-out stands (it starts at rest) until it starts
    keep = (plan.vehicle_kind == EVENT_CUT_IN) & waiting
    if keep.any():
        error = _gaps(plan, fleet, s)[keep] - _station_gap(plan, tick)[keep]
        station = np.clip(-0.6 * error + 1.0 * (v[0] - v[idx[keep]]), -3.0, 1.5)
        # it waits by driving slowly, never by standing in its lane
        station = np.where(v[idx[keep]] > CUT_IN_MIN_SPEED_MPS, station, np.maximum(station, 0.0))
        acc[idx[keep]] = np.minimum(acc[idx[keep]], station)
    for vehicle, first, last, decel in brake:
        if first <= tick <= last:
            acc[int(vehicle)] = min(acc[int(vehicle)], -decel)
    return acc


def _walkers(crossings: Crossings, start: np.ndarray, progress: np.ndarray, tick: int) -> tuple[np.ndarray, np.ndarray]:
    on = (start >= 0) & (start <= tick) & (progress < crossings.length)
    if not on.any():
        return np.zeros((0, len(WALK_LOOKAHEAD_S), 2)), np.zeros(0)
    ahead = progress[on, None] + crossings.speed[on, None] * np.array(WALK_LOOKAHEAD_S)[None, :]
    ahead = np.minimum(ahead, crossings.length[on, None])
    unit = (crossings.end[on] - crossings.start[on]) / crossings.length[on, None]
    pts = crossings.start[on, None, :] + ahead[..., None] * unit[:, None, :]
    return pts, crossings.size[on, 0]


def _step_walkers(crossings: Crossings, start: np.ndarray, progress: np.ndarray, tick: int, veh_xy: np.ndarray,
                  veh_heading: np.ndarray, veh_size: np.ndarray, dt: float) -> np.ndarray:
    """Progress after one tick: walk on unless a vehicle covers the next step; step
    back from one whose body comes close (a long vehicle's swinging rear in a turn)."""
    walking = (start >= 0) & (start <= tick) & (progress < crossings.length)
    if not walking.any():
        return progress

    def near(walked: np.ndarray, margin: float) -> np.ndarray:
        d = crossings.xy(walked)[:, None, :] - veh_xy[None, :, :]  # (Q, N, 2)
        c, s = np.cos(veh_heading), np.sin(veh_heading)
        lon = d[..., 0] * c + d[..., 1] * s
        lat = -d[..., 0] * s + d[..., 1] * c
        return ((np.abs(lon) < veh_size[:, 0] / 2 + margin + crossings.size[:, None, 0] / 2)
                & (np.abs(lat) < veh_size[:, 1] / 2 + margin + crossings.size[:, None, 1] / 2)).any(axis=1)

    ahead = near(np.minimum(progress + crossings.speed * dt + 0.4, crossings.length), 0.3)
    crowded = near(progress, 0.25)
    step = np.where(crowded, -1.5 * crossings.speed * dt, np.where(ahead, 0.0, crossings.speed * dt))
    return np.clip(progress + np.where(walking, step, 0.0), 0.0, crossings.length)


# --------------------------------------------------------------------------- placement


def event_rng(root: np.random.SeedSequence, kind: int) -> np.random.Generator:
    """The stream of one event kind, independent of every other draw of the scene."""
    key = root.spawn_key + (EVENT_STREAM, kind)
    return np.random.default_rng(np.random.SeedSequence(root.entropy, spawn_key=key))


def route_lanes(road_map: RoadMap, xy: np.ndarray, heading: np.ndarray,
                margin_m: float | None = None) -> tuple[np.ndarray, ...]:
    """Where points (K, 2) travelling at ``heading`` lie on the road: edge (K,) (-1 off
    the roads' stretches ``margin_m`` (default: the stop line) or more from their nodes),
    along coordinate u, the travel direction along the edge (+-1) and the distance right
    of the centreline (K,)."""
    margin = road_map.stop_line if margin_m is None else margin_m
    k = len(xy)
    edge = np.full(k, -1)
    u_out, direction, right = np.zeros(k), np.zeros(k), np.zeros(k)
    for e in road_map.edges:
        u = xy[:, e.axis]
        inside = (u > e.u0 + margin) & (u < e.u1 - margin)
        if not inside.any():
            continue
        c, dc = e.cross(u)
        sign = 1.0 if e.axis == 0 else -1.0
        d = sign * (xy[:, 1 - e.axis] - c) / np.sqrt(1.0 + dc * dc)
        on = inside & (np.abs(d) < road_map.road_half_width)
        _, tangent, _ = e.frame(u)
        along = np.cos(heading) * tangent[:, 0] + np.sin(heading) * tangent[:, 1]
        edge[on] = e.index
        u_out[on] = u[on]
        direction[on] = np.where(along[on] >= 0, 1.0, -1.0)
        right[on] = -direction[on] * d[on]
    return edge, u_out, direction, right


def _poisson_marks(rng: np.random.Generator, per_unit: float, total: float, draws: int) -> list[tuple[float, np.ndarray]]:
    """Points of a Poisson process of rate ``per_unit`` on [0, total], each with ``draws`` uniforms."""
    out: list[tuple[float, np.ndarray]] = []
    if per_unit <= 0:
        return out
    x = 0.0
    while True:
        u = rng.random(1 + draws)
        x += -np.log(1.0 - u[0]) / per_unit
        if x > total:
            return out
        out.append((x, u[1:]))


def _at_eligible(cum: np.ndarray, x: float) -> int:
    """Index of the route sample where the eligible length ``cum`` first reaches ``x``."""
    return int(np.searchsorted(cum, x, side="left"))


def _stable_end(lane_ok: np.ndarray, i: int) -> int:
    """Last index of the run of ``lane_ok`` samples that contains ``i``."""
    bad = np.flatnonzero(~lane_ok[i:])
    return len(lane_ok) - 1 if not len(bad) else i + int(bad[0]) - 1


def place(road_map: RoadMap, fleet: Fleet, parked: Boxes, s: np.ndarray, v: np.ndarray, root: np.random.SeedSequence,
          config: WorldConfig) -> tuple[EventPlan, dict[str, np.ndarray]]:
    """The events of a scene from the fleet's state when the warm-up ends.

    Returns the plan and the event vehicles to add to the fleet (``size``, ``colour``,
    ``desired``, ``s``, ``v``), all on the ego's route.
    """
    ev: EventConfig = config.events
    route = fleet.routes[0]
    lw = road_map.lane_width
    rhw = road_map.road_half_width
    ego_len = fleet.size[0, 0]
    s_ego, v_desired = float(s[0]), float(fleet.desired_speed[0])
    reach = min(s_ego + (v_desired + 1.0) * ev.horizon_s, route.length - 80.0)
    ks = np.arange(int(np.ceil(s_ego / ROUTE_STEP_M)), int(reach / ROUTE_STEP_M))
    rs = ks * ROUTE_STEP_M
    xy, heading = route.xy[ks], route.heading[ks]
    edge, u, direction, right = route_lanes(road_map, xy, heading)
    stops = np.concatenate([route.event_s_stop, [np.inf]])
    exits = np.concatenate([[-np.inf], route.event_s_exit])
    nxt = np.searchsorted(stops, rs)
    mid_block = (edge >= 0) & (stops[nxt] - rs > MID_BLOCK_M) & (rs - exits[nxt] > MID_BLOCK_M)
    lane = np.where(right < lw, 0, 1)
    lane_ok = mid_block & (np.abs(right - (lane + 0.5) * lw) < 0.15)
    ahead = rs > s_ego + 20.0  # nothing starts right beside the ego

    # ---- pedestrians
    kinds, starts, ends, speeds, route_s, to_lane, leads, sizes = [], [], [], [], [], [], [], []
    crng = event_rng(root, EVENT_CROSSWALK)
    jrng = event_rng(root, EVENT_JAYWALK)

    def add_crossing(kind: int, i: int, e_idx: int, u_c: float, dirn: float, draw: np.ndarray) -> None:
        speed = ev.crossing_speed_mps[0] + draw[0] * (ev.crossing_speed_mps[1] - ev.crossing_speed_mps[0])
        lead = ev.crossing_lead_s[0] + draw[1] * (ev.crossing_lead_s[1] - ev.crossing_lead_s[0])
        far = draw[2] < ev.far_side_fraction
        q0 = (rhw + road_map.curb_width + CURB_STEP_M) * (1.0 if far else -1.0)  # left of travel
        e = road_map.edges[e_idx]
        p0, p1 = e.point(np.array(u_c), np.array(dirn * q0)), e.point(np.array(u_c), np.array(-dirn * q0))
        r_here = float(right[i])
        to = abs(q0) - (r_here + lw / 2) if not far else abs(q0) + (r_here - lw / 2)
        size = np.array([0.5 + 0.25 * draw[3], 0.5 + 0.2 * draw[4], 1.55 + 0.37 * draw[5]])
        kinds.append(kind), starts.append(p0), ends.append(p1), speeds.append(speed)
        route_s.append(float(rs[i])), to_lane.append(max(to - size[1] / 2, 0.0)), leads.append(lead)
        sizes.append(size)

    centre_off = rhw + 1.75  # crosswalk centre from the node centre
    considered = 0
    for j, (node, approach, turn, stop, exit_) in enumerate(zip(route.event_node, route.event_approach,
                                                              route.event_turn, route.event_s_stop,
                                                              route.event_s_exit)):
        h_in = HEADING_ANGLES[approach]
        h_out = h_in + {TURN_LEFT: np.pi / 2, TURN_RIGHT: -np.pi / 2}.get(int(turn), 0.0)
        for side, (h, sign, guess) in enumerate(((h_in, -1.0, stop + 1.75), (h_out, 1.0, exit_ - 1.75))):
            draw = crng.random(7)  # drawn for every crosswalk, taken or not
            if not s_ego + 5.0 < guess < reach:
                continue
            considered += 1
            if draw[6] >= ev.crosswalk_p:
                continue
            centre = road_map.nodes[node] + sign * centre_off * np.array([np.cos(h), np.sin(h)])
            e_c, u_c, dir_c, _ = route_lanes(road_map, centre[None], np.array([h]), margin_m=rhw)
            if e_c[0] < 0:
                continue
            # the route sample nearest the crossing line (the road is straight there)
            t = np.array([np.cos(h), np.sin(h)])
            near = np.flatnonzero(np.abs(rs - guess) < 8.0)
            if not len(near):
                continue
            i = int(near[np.argmin(np.abs((xy[near] - centre) @ t))])
            if edge[i] < 0:  # the ego is inside the junction there: measure its lane from the centreline
                right_i = float(-(xy[i] - centre) @ np.array([-t[1], t[0]]))
                right[i] = min(max(right_i, 0.0), 2 * lw)
            add_crossing(EVENT_CROSSWALK, i, int(e_c[0]), float(u_c[0]), float(dir_c[0]), draw)

    cum = np.cumsum(mid_block & ahead) * ROUTE_STEP_M
    jay_m = float(cum[-1]) if len(cum) else 0.0
    for x, draw in _poisson_marks(jrng, ev.jaywalk_per_km / 1000.0, float(cum[-1]) if len(cum) else 0.0, 6):
        i = _at_eligible(cum, x)
        add_crossing(EVENT_JAYWALK, i, int(edge[i]), float(u[i]), float(direction[i]), draw)

    q = len(speeds)
    crossings = Crossings(np.array(kinds, dtype=np.int64), np.array(starts).reshape(q, 2),
                          np.array(ends).reshape(q, 2), np.array(speeds), np.array(route_s),
                          np.array(to_lane), np.array(leads), np.array(sizes).reshape(q, 3))

    # ---- vehicles
    pos, _ = fleet.pose(s)
    vk, off0, dur, lead_v, gap_v, force, vs, vv, vsize, vcol, vdes = [], [], [], [], [], [], [], [], [], [], []
    prng = event_rng(root, EVENT_PULL_OUT)
    pull_ok = lane_ok & (lane == 1) & ahead
    cum = np.cumsum(pull_ok) * ROUTE_STEP_M
    pull_m = float(cum[-1]) if len(cum) else 0.0
    taken: list[np.ndarray] = []
    marks = _poisson_marks(prng, ev.pull_out_per_km / 1000.0, float(cum[-1]) if len(cum) else 0.0, 4)
    p_size, p_colour = sample_vehicle_sizes(prng, len(marks)), sample_vehicle_colours(prng, len(marks))
    for (x, draw), size, colour in zip(marks, p_size, p_colour):
        size[0] = min(size[0], 5.2)
        # the first spot from the mark on, within 30 m of eligible route, clear of other vehicles
        for i in np.flatnonzero(pull_ok & (cum >= x) & (cum < x + 30.0)):
            off = -(2 * lw + 0.35 + size[1] / 2 - float(right[i]))
            here = xy[i] + off * np.array([-np.sin(heading[i]), np.cos(heading[i])])
            others = np.concatenate([parked.centre, pos, np.array(taken).reshape(-1, 2)])
            if not len(others) or np.min(np.linalg.norm(others - here, axis=1)) >= PLACE_CLEARANCE_M:
                break
        else:
            continue
        taken.append(here)
        vk.append(EVENT_PULL_OUT), off0.append(off), vs.append(float(rs[i])), vv.append(0.0), vsize.append(size)
        dur.append(ev.pull_out_duration_s[0] + draw[1] * (ev.pull_out_duration_s[1] - ev.pull_out_duration_s[0]))
        lead_v.append(ev.pull_out_lead_s[0] + draw[2] * (ev.pull_out_lead_s[1] - ev.pull_out_lead_s[0]))
        gap_v.append(0.0), force.append(np.inf)
        vcol.append(colour)
        vdes.append(min(8.0 + 6.0 * draw[3], v_desired + 1.0))

    krng = event_rng(root, EVENT_CUT_IN)
    marks = _poisson_marks(krng, ev.cut_in_per_min / 60.0, ev.horizon_s, 3)
    k_size, k_colour = sample_vehicle_sizes(krng, len(marks)), sample_vehicle_colours(krng, len(marks))
    hold_tick, hold_gap = [-1] * len(vk), [0.0] * len(vk)
    for j, ((t_k, draw), size, colour) in enumerate(zip(marks, k_size, k_colour)):
        slower = ev.cut_in_slower_mps[0] + draw[0] * (ev.cut_in_slower_mps[1] - ev.cut_in_slower_mps[0])
        gap = ev.cut_in_gap_m[0] + draw[1] * (ev.cut_in_gap_m[1] - ev.cut_in_gap_m[0])
        size[0] = min(size[0], 5.5)
        gap0 = gap + 8.0 + 20.0 * j  # later ones wait further ahead
        want = s_ego + ego_len / 2 + size[0] / 2 + gap0
        # the first spot from there on with 35 m of straight lane ahead, clear of other vehicles
        for i in range(int(np.searchsorted(rs, want)), len(rs)):
            if not (lane_ok[i] and (_stable_end(lane_ok, i) - i) * ROUTE_STEP_M >= 35.0):
                continue
            off = -lw if lane[i] == 0 else lw
            here = xy[i] + off * np.array([-np.sin(heading[i]), np.cos(heading[i])])
            others = np.concatenate([pos, np.array(taken).reshape(-1, 2)])
            if np.min(np.linalg.norm(others - here, axis=1)) >= PLACE_CLEARANCE_M:
                break
        else:
            continue
        taken.append(here)
        d_s = ev.cut_in_duration_s[0] + draw[2] * (ev.cut_in_duration_s[1] - ev.cut_in_duration_s[0])
        desired = max(v_desired - slower, 3.0)
        vk.append(EVENT_CUT_IN), off0.append(off), vs.append(float(rs[i])), vsize.append(size), dur.append(d_s)
        vv.append(float(v[0])), lead_v.append(0.0), gap_v.append(gap)
        hold_tick.append(int(round(t_k * TICK_RATE_HZ)))
        hold_gap.append(float(rs[i] - size[0] / 2 - s_ego - ego_len / 2))
        # the lane change ends before the straight stretch does
        force.append(rs[_stable_end(lane_ok, i)] - desired * d_s - 5.0)
        vcol.append(colour)
        vdes.append(desired)
    hold_tick += [-1] * (len(vk) - len(hold_tick))
    hold_gap += [0.0] * (len(vk) - len(hold_gap))

    nv = len(vk)
    exposure = {"crosswalk_crossing": float(considered), "jaywalking": jay_m / 1000.0,
                "pull_out": pull_m / 1000.0, "cut_in": ev.horizon_s / 60.0}
    plan = EventPlan(crossings, len(fleet.routes), np.array(vk, dtype=np.int64), np.array(off0), np.array(dur),
                     np.array(lead_v), np.array(gap_v), np.array(force), np.array(hold_tick, dtype=np.int64),
                     np.array(hold_gap), exposure)
    added = {"size": np.array(vsize).reshape(nv, 3), "colour": np.array(vcol, dtype=np.uint8).reshape(nv, 3),
             "desired": np.array(vdes), "s": np.array(vs), "v": np.array(vv)}
    return plan, added


# --------------------------------------------------------------------------- the run


def simulate(fleet: Fleet, lights: TrafficLights, road_map: RoadMap, parked: Boxes, fleet_colours: np.ndarray,
             s_init: np.ndarray, v_init: np.ndarray, warmup_ticks: int, scene_ticks: int,
             root: np.random.SeedSequence, config: WorldConfig,
             params: IdmParams) -> tuple[Fleet, np.ndarray, TrafficLog, ScenarioEvents]:
    """``traffic.simulate`` with the scenario events: the warm-up without them, then the
    events placed (``place``) and the scene run with their rules. Returns the fleet with
    the event vehicles added, its colours, the log and the events."""
    dt = 1.0 / TICK_RATE_HZ
    park = (parked.centre, parked.heading, parked.size[:, 0])
    s = np.asarray(s_init, dtype=np.float64).copy()
    v = np.asarray(v_init, dtype=np.float64).copy()
    for tick in range(warmup_ticks):
        s, v = ballistic(s, v, accelerations(fleet, lights, park, s, v, tick * dt), dt)

    plan, added = place(road_map, fleet, parked, s, v, root, config)
    nv = len(added["s"])
    fleet = Fleet(fleet.routes + [fleet.routes[0]] * nv, np.concatenate([fleet.size, added["size"]]),
                  np.concatenate([fleet.desired_speed, added["desired"]]), params)
    colours = np.concatenate([fleet_colours, added["colour"]])
    s, v = np.concatenate([s, added["s"]]), np.concatenate([v, added["v"]])
    n = len(s)
    crossings = plan.crossings
    q = len(crossings)
    vehicle_start = np.full(nv, -1, dtype=np.int64)
    crossing_start = np.full(q, -1, dtype=np.int64)
    progress = np.zeros(q)
    brakes: list[list[float]] = []
    brng = event_rng(root, EVENT_HARD_BRAKE)
    p_tick = config.events.hard_brake_per_min / 60.0 / TICK_RATE_HZ
    horizon_ticks = int(round(config.events.horizon_s * TICK_RATE_HZ))
    ev = config.events
    half = fleet.size[:, 0] / 2
    idx_v = plan.first_vehicle + np.arange(nv)
    log_s, log_v, log_a, log_p, bound, leader_log = [], [], [], [], [], []
    exposed = 0
    for k in range(scene_ticks):
        t = (warmup_ticks + k) * dt
        front = s[0] + half[0]
        # --- starts, from the state at this tick
        if q:
            dist = crossings.route_s - front
            go = (crossing_start < 0) & (dist > -2.0) & (dist <= v[0] * (crossings.to_lane_m / crossings.speed
                                                                         + crossings.lead_s))
            crossing_start[go & (k < horizon_ticks)] = k
        if nv:
            rear_gap = s[idx_v] - half[idx_v] - front
            pull = (plan.vehicle_kind == EVENT_PULL_OUT) & (rear_gap <= v[0] * plan.lead_s) & (rear_gap > 0)
            due = (k >= plan.hold_tick) & ((rear_gap <= plan.gap_m + 2.0) | (k >= plan.hold_tick + 4 * TICK_RATE_HZ))
            cut = (plan.vehicle_kind == EVENT_CUT_IN) & ((rear_gap <= plan.gap_m) | due | (s[idx_v] >= plan.force_s))
            vehicle_start[(vehicle_start < 0) & (pull | cut)] = k
        offset, rate = _offsets(plan, vehicle_start, n, k)
        pos, head = fleet.pose(s, offset)
        explain: dict[str, np.ndarray] = {}
        walkers = _walkers(crossings, crossing_start, progress, k)
        acc = accelerations(fleet, lights, park, s, v, t, offset=offset, walkers=walkers, explain=explain)
        # --- a hard brake of the ego's leader: one draw set per tick, used or not
        draw = brng.random(3)
        lead = int(explain["leader"][0])
        if k < horizon_ticks and 0 < lead < n and v[lead] > LEADER_MOVING_MPS:
            gap = np.hypot(*(pos[lead] - pos[0])) - half[0] - half[lead]
            busy = any(b[0] == lead and b[2] >= k for b in brakes)
            exposed += int(gap < LEADER_RANGE_M and not busy)
            if gap < LEADER_RANGE_M and not busy and draw[0] < p_tick:
                decel = ev.hard_brake_decel_mps2[0] + draw[1] * (ev.hard_brake_decel_mps2[1] - ev.hard_brake_decel_mps2[0])
                dur = ev.hard_brake_duration_s[0] + draw[2] * (ev.hard_brake_duration_s[1] - ev.hard_brake_duration_s[0])
                brakes.append([lead, k, k + int(round(dur * TICK_RATE_HZ)) - 1, decel])
        acc = _override(plan, vehicle_start, np.array(brakes).reshape(-1, 4), fleet, k, s, v, acc)
        log_s.append(s.copy())
        log_v.append(v.copy())
        log_a.append(acc.copy())
        log_p.append(progress.copy())
        bound.append(int(explain["bound"][0]))
        leader_log.append(lead)
        head = head + np.clip(np.arctan2(rate, np.maximum(v, 1.0)), -0.6, 0.6)
        progress = _step_walkers(crossings, crossing_start, progress, k, pos, head, fleet.size, dt)
        s, v = ballistic(s, v, acc, dt)

    log = TrafficLog(np.array(log_s), np.array(log_v), np.array(log_a))
    record = EventLog(vehicle_start, crossing_start, np.array(brakes, dtype=np.float64).reshape(-1, 4),
                      np.array(log_p).reshape(scene_ticks, q), np.array(bound, dtype=np.int64),
                      np.array(leader_log, dtype=np.int64), exposed)
    return fleet, colours, log, ScenarioEvents(plan, record)



@dataclass(frozen=True)
class Occurrence:
    """One event that happened: its kind (``EVENT_*``), the scene agent that did it
    (``Frame.agent_ids`` numbering) and its first and last scene tick."""

    kind: int
    agent: int
    first_tick: int
    last_tick: int

    @property
    def name(self) -> str:
        return EVENT_NAMES[self.kind]


def occurrences(events: ScenarioEvents, num_fleet: int, num_parked: int, num_sidewalk: int,
                num_ticks: int) -> list[Occurrence]:
    """Every event that started in a run, in the order (pedestrians, vehicles, brakes)."""
    plan, log = events.plan, events.log
    out = []
    first_ped = num_fleet - 1 + num_parked + num_sidewalk
    length = plan.crossings.length
    for i, start in enumerate(log.crossing_start):
        if start < 0:
            continue
        done = np.flatnonzero(log.progress[:, i] >= length[i] - 1e-9)
        last = int(done[0]) if len(done) else num_ticks - 1
        out.append(Occurrence(int(plan.crossings.kind[i]), first_ped + i, int(start), last))
    for j, start in enumerate(log.vehicle_start):
        if start < 0:
            continue
        last = min(int(start + round(plan.duration_s[j] * TICK_RATE_HZ)), num_ticks - 1)
        out.append(Occurrence(int(plan.vehicle_kind[j]), plan.first_vehicle + j - 1, int(start), last))
    for vehicle, first, last, _ in log.brake:
        out.append(Occurrence(EVENT_HARD_BRAKE, int(vehicle) - 1, int(first), min(int(last), num_ticks - 1)))
    return out
