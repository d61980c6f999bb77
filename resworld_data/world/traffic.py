"""Traffic: vehicles (the ego among them) driving their routes, at 12 Hz.

Each moving vehicle follows its route (``routes.Route``) with the Intelligent Driver
Model (Treiber et al. 2000): it keeps a desired speed, slows for curves ahead (lateral
acceleration limit), follows the nearest vehicle on its path, and stops at a virtual
obstacle for a red light or, when turning left, for oncoming traffic, and (with the
scenario events of ``events.py``) for a pedestrian crossing its path. Intersections
run two signal phases (roads along x, then roads along y) with an all-red clearance.

State per vehicle is its arc length ``s`` and speed ``v``; the whole fleet is stepped
together with numpy (routes padded to one array), so a 25 s run takes well under a
second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import TICK_RATE_HZ, WorldConfig
from .roads import TURN_LEFT, wrap_angle
from .routes import ROUTE_STEP_M, Route


@dataclass(frozen=True)
class IdmParams:
    """Car-following and comfort limits shared by all vehicles (SI units)."""

    max_accel: float = 1.5  # a
    comfort_decel: float = 2.0  # b
    min_gap_m: float = 2.5  # s0
    headway_s: float = 1.3  # T
    exponent: float = 4.0  # delta
    max_lateral_accel: float = 2.5  # for the curve speed limit
    max_decel: float = 8.0  # physical braking limit
    stop_decel: float = 5.0  # stops for a light only if it can brake this gently
    lookahead_m: float = 60.0
    lookahead_step_m: float = 1.5
    path_radius_m: float = 1.9  # a vehicle this close to my path is "on" it


@dataclass(frozen=True)
class TrafficLights:
    """Two-phase signal plan per node: along-x green, clearance, along-y green, clearance."""

    offset_s: np.ndarray  # (nodes,)
    green_s: np.ndarray  # (nodes,)
    clearance_s: float

    @staticmethod
    def generate(num_nodes: int, rng: np.random.Generator, config: WorldConfig) -> "TrafficLights":
        green = rng.uniform(*config.green_s, num_nodes)
        offset = rng.random(num_nodes) * 2 * (green + config.clearance_s)
        return TrafficLights(offset, green, config.clearance_s)

    def is_green(self, node: np.ndarray, axis: np.ndarray, t: float) -> np.ndarray:
        """Whether the approaches along ``axis`` (0 = x, 1 = y) of ``node`` have green at ``t``."""
        g = self.green_s[node]
        phase = np.mod(t + self.offset_s[node], 2 * (g + self.clearance_s))
        start = np.where(axis == 0, 0.0, g + self.clearance_s)
        return (phase >= start) & (phase < start + g)


class Fleet:
    """Routes of all moving vehicles padded into arrays for vectorised stepping.

    Vehicle 0 is the ego. Route positions refer to each vehicle's box centre.
    """

    def __init__(self, routes: list[Route], sizes: np.ndarray, desired_speed: np.ndarray,
                 params: IdmParams) -> None:
        self.routes = routes
        self.size = np.asarray(sizes, dtype=np.float64)  # (N, 3)
        self.desired_speed = np.asarray(desired_speed, dtype=np.float64)
        self.params = params
        n = len(routes)
        k = max(len(r.xy) for r in routes)
        self.num_points = np.array([len(r.xy) for r in routes])
        self.xy = np.zeros((n, k, 2))
        self.heading = np.zeros((n, k))
        self.curve_speed = np.zeros((n, k))
        e = max(len(r.event_node) for r in routes) + 1
        big = 1e9  # padding event that is never reached
        self.ev_stop = np.full((n, e), big)
        self.ev_exit = np.full((n, e), big)
        self.ev_node = np.zeros((n, e), dtype=np.int64)
        self.ev_approach = np.zeros((n, e), dtype=np.int64)
        self.ev_turn = np.full((n, e), -1, dtype=np.int64)
        for i, r in enumerate(routes):
            m = len(r.xy)
            self.xy[i, :m], self.xy[i, m:] = r.xy, r.xy[-1]
            self.heading[i, :m], self.heading[i, m:] = r.heading, r.heading[-1]
            vc = np.sqrt(params.max_lateral_accel / np.maximum(np.abs(r.curvature), 1e-4))
            self.curve_speed[i, :m], self.curve_speed[i, m:] = vc, vc[-1]
            q = len(r.event_node)
            self.ev_stop[i, :q] = r.event_s_stop
            self.ev_exit[i, :q] = r.event_s_exit
            self.ev_node[i, :q] = r.event_node
            self.ev_approach[i, :q] = r.event_approach
            self.ev_turn[i, :q] = r.event_turn
        self.route_length = (self.num_points - 1) * ROUTE_STEP_M

    def pose(self, s: np.ndarray, offset: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, ..., 2) and headings (N, ...) of every vehicle at arc lengths ``s`` (N, ...).

        ``offset`` (N, ...) shifts each position that many metres left of its route
        (scenario events: a vehicle in the next lane or the shoulder of its route).
        """
        if offset is not None:
            xy, heading = self.pose(s)
            return xy + np.asarray(offset)[..., None] * np.stack([-np.sin(heading), np.cos(heading)], axis=-1), heading
        s = np.asarray(s, dtype=np.float64)
        f = np.clip(s / ROUTE_STEP_M, 0.0, (self.num_points - 1).reshape((-1,) + (1,) * (s.ndim - 1)) - 1e-6)
        i = np.floor(f).astype(np.int64)
        w = f - i
        rows = np.arange(len(self.routes)).reshape((-1,) + (1,) * (s.ndim - 1))
        xy = self.xy[rows, i] * (1 - w)[..., None] + self.xy[rows, i + 1] * w[..., None]
        heading = self.heading[rows, i] * (1 - w) + self.heading[rows, i + 1] * w
        return xy, heading

    def gather(self, table: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Nearest route sample of a per-point ``table`` (N, K) at arc lengths ``s`` (N, ...)."""
        idx = np.clip(np.round(s / ROUTE_STEP_M).astype(np.int64), 0, table.shape[1] - 1)
        flat = np.take_along_axis(table, idx.reshape(len(idx), -1), axis=1)
        return flat.reshape(idx.shape)


@dataclass(frozen=True)
class TrafficLog:
    """Arc length, speed and acceleration of every fleet vehicle at every scene tick (T, N)."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray


# What bounds a vehicle's acceleration (``accelerations(explain=...)``): the free road
# (desired speed, curves), a vehicle ahead, a pedestrian on the path, a stop line
# (red light, left-turn yield), the route's end.
BOUND_FREE, BOUND_VEHICLE, BOUND_WALKER, BOUND_STOP, BOUND_END = range(5)
BOUND_MARGIN_MPS2 = 0.3  # a term bounds only when it is this far below the free-road acceleration


def _idm(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, p: IdmParams) -> np.ndarray:
    """IDM acceleration; ``gap`` = inf where there is nothing ahead."""
    free = 1.0 - (v / np.maximum(v0, 0.1)) ** p.exponent
    s_star = p.min_gap_m + v * p.headway_s + v * (v - v_lead) / (2.0 * np.sqrt(p.max_accel * p.comfort_decel))
    interaction = np.where(np.isfinite(gap), (np.maximum(s_star, 0.0) / np.maximum(gap, 0.1)) ** 2, 0.0)
    return p.max_accel * (free - interaction)


def accelerations(fleet: Fleet, lights: TrafficLights, parked: tuple[np.ndarray, np.ndarray, np.ndarray],
                  s: np.ndarray, v: np.ndarray, t: float,
                  pose: tuple[np.ndarray, np.ndarray] | None = None, offset: np.ndarray | None = None,
                  walkers: tuple[np.ndarray, np.ndarray] | None = None,
                  explain: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """IDM acceleration (N,) of every fleet vehicle at arc lengths ``s`` and speeds ``v`` (N,), time ``t``.

    Args:
        parked: (centre (P, 2), heading (P,), length (P,)) of static vehicles, obstacles only.
        t: seconds on the signal clock (warm-up included).
        pose: where the vehicles stand as obstacles to each other, (N, 2) centres and
            (N,) headings; ``fleet.pose(s)`` when None. A vehicle driven by something
            other than this model (the closed-loop ego) is seen where it really is,
            while its ``s`` (its progress along its route) still places it for the
            signals and for junction yielding.
        offset: (N,) metres left of its route each vehicle drives (``Fleet.pose``); its
            look-ahead runs along the shifted path. None: every vehicle on its route.
        walkers: pedestrians on the road as (positions (Q, H, 2) now and at the next
            instants of their walk, length (Q,)): a vehicle stops before any of these
            points that lies on its path ahead of its front, whatever the heading.
        explain: filled, when given, with ``leader`` (N,) the index (fleet, then
            parked) of the vehicle each one follows or -1, and ``bound`` (N,) the
            ``BOUND_*`` term that limits its acceleration.
    """
    p = fleet.params
    n = len(fleet.routes)
    park_xy, park_heading, park_len = parked
    lengths = np.concatenate([fleet.size[:, 0], park_len])
    half_len = fleet.size[:, 0] / 2
    offsets = np.arange(1, int(p.lookahead_m / p.lookahead_step_m) + 1) * p.lookahead_step_m  # (K,)
    not_self = ~np.eye(n, len(lengths), dtype=bool)[:, None, :]  # (N, 1, M)
    rows = np.arange(n)

    pos, head = fleet.pose(s, offset) if pose is None else pose  # (N, 2), (N,)
    # next intersection event: the first whose exit the vehicle's rear has not passed
    ev = np.sum(fleet.ev_exit + half_len[:, None] < s[:, None], axis=1)
    ev_stop = fleet.ev_stop[rows, ev]
    ev_node = fleet.ev_node[rows, ev]
    ev_app = fleet.ev_approach[rows, ev]
    ev_turn = fleet.ev_turn[rows, ev]
    to_stop = ev_stop - s - half_len  # front bumper to stop line
    inside = to_stop < 0.0

    # --- vehicles on my path ahead (moving ones, then parked ones)
    ahead_s = s[:, None] + offsets[None, :]  # (N, K)
    ahead_xy, ahead_head = fleet.pose(ahead_s, None if offset is None else np.repeat(offset[:, None], len(offsets), 1))
    all_xy = np.concatenate([pos, park_xy])  # (M, 2)
    all_head = np.concatenate([head, park_heading])
    all_v = np.concatenate([v, np.zeros(len(park_len))])
    all_inside = np.concatenate([inside, np.zeros(len(park_len), dtype=bool)])
    dx = all_xy[None, None, :, 0] - ahead_xy[:, :, None, 0]  # (N, K, M)
    dy = all_xy[None, None, :, 1] - ahead_xy[:, :, None, 1]
    near = (dx * dx + dy * dy < p.path_radius_m ** 2) & not_self
    ni, ki, mi = np.nonzero(near)
    hk = ahead_head[ni, ki]
    along = dx[ni, ki, mi] * np.cos(hk) + dy[ni, ki, mi] * np.sin(hk)
    dpsi = np.abs(wrap_angle(all_head[mi] - hk))
    same_way = dpsi < 1.0
    # crossing vehicles count only while they are inside an intersection, and only
    # for vehicles that have not entered one: whoever is inside has the right of way
    crossing = ~same_way & all_inside[mi] & ~inside[ni] & (offsets[ki] < 25.0)
    ok = same_way | crossing
    ni, mi = ni[ok], mi[ok]
    pair_gap = offsets[ki[ok]] + along[ok] - 0.5 * (fleet.size[ni, 0] + lengths[mi])
    gap = np.full(n, np.inf)
    np.minimum.at(gap, ni, pair_gap)
    v_lead = np.zeros(n)  # leader speed along my path; crossing traffic counts as standing
    best = pair_gap == gap[ni]
    lead_dpsi = dpsi[ok][best]
    v_lead[ni[best]] = np.where(lead_dpsi < 1.0, all_v[mi[best]] * np.cos(lead_dpsi), 0.0)
    if explain is not None:
        leader = np.full(n, -1, dtype=np.int64)
        leader[ni[best]] = mi[best]
        explain["leader"] = leader

    # --- desired speed, lowered ahead of curves
    vc_now = fleet.gather(fleet.curve_speed, s)
    vc_ahead = fleet.gather(fleet.curve_speed, ahead_s)
    v_allow = np.sqrt(vc_ahead ** 2 + 2.0 * p.comfort_decel * offsets[None, :]).min(axis=1)
    v0 = np.minimum(fleet.desired_speed, np.minimum(vc_now, v_allow))

    acc = _idm(v, v0, gap, v_lead, p)
    terms = [acc]

    # --- pedestrians on the road: standing obstacles wherever their walk meets my path
    if walkers is not None and len(walkers[1]):
        w_xy, w_len = walkers
        per = w_xy.shape[1]
        flat = w_xy.reshape(-1, 2)
        wx = flat[None, None, :, 0] - ahead_xy[:, :, None, 0]  # (N, K, Q*H)
        wy = flat[None, None, :, 1] - ahead_xy[:, :, None, 1]
        wi, wk, wq = np.nonzero(wx * wx + wy * wy < p.path_radius_m ** 2)
        hk = ahead_head[wi, wk]
        w_along = wx[wi, wk, wq] * np.cos(hk) + wy[wi, wk, wq] * np.sin(hk)
        w_gap = offsets[wk] + w_along - 0.5 * (fleet.size[wi, 0] + w_len[wq // per])
        ahead_of_me = w_gap >= 0.0  # one already beside my bonnet is passing me, not blocking
        walk_gap = np.full(n, np.inf)
        np.minimum.at(walk_gap, wi[ahead_of_me], w_gap[ahead_of_me])
        terms.append(_idm(v, v0, walk_gap, np.zeros(n), p))
    else:
        terms.append(np.full(n, np.inf))

    # --- virtual stops: red light, left-turn yield, end of route
    axis = ev_app // 2
    red = ~lights.is_green(ev_node, axis, t) & (ev_turn >= 0)
    can_stop = v * v <= 2.0 * p.stop_decel * np.maximum(to_stop, 0.0) + 1.0
    stop_red = red & ~inside & can_stop
    opposing = ((ev_node[None, :] == ev_node[:, None]) & (ev_app[None, :] == (ev_app[:, None] ^ 1))
                & (ev_turn[None, :] != TURN_LEFT) & (ev_turn[None, :] >= 0))
    # an oncoming vehicle matters when it is inside, or moving and close in time
    oncoming_near = inside[None, :] | ((v[None, :] > 1.0) & (to_stop[None, :] < 5.0 * v[None, :] + 5.0))
    must_yield = ((ev_turn == TURN_LEFT) & ~inside & (to_stop < 40.0)
                  & np.any(opposing & oncoming_near, axis=1))
    stop_gap = np.where(stop_red | must_yield, to_stop + p.min_gap_m - 0.5, np.inf)
    # the end of a route is an obstacle only once it is within sight, like any other:
    # a far end would brake everyone a little and tie the world to the scene's length
    to_end = fleet.route_length - s - half_len
    end_gap = np.where(to_end <= p.lookahead_m, to_end + p.min_gap_m, np.inf)
    for g in (stop_gap, end_gap):
        terms.append(_idm(v, v0, g, np.zeros(n), p))
    acc = terms[0]
    for term in terms[1:]:
        acc = np.minimum(acc, term)
    if explain is not None:
        free = _idm(v, v0, np.full(n, np.inf), np.zeros(n), p)
        bound = np.argmin(np.stack(terms), axis=0) + 1
        explain["bound"] = np.where(acc < free - BOUND_MARGIN_MPS2, bound, BOUND_FREE)
    return np.clip(acc, -p.max_decel, p.max_accel)


def ballistic(s: np.ndarray, v: np.ndarray, acc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and speed after ``dt`` at constant ``acc``, stopping rather than reversing."""
    v_new = v + acc * dt
    stopping = v_new < 0.0
    ds = np.where(stopping, -0.5 * v * v / np.minimum(acc, -1e-9), v * dt + 0.5 * acc * dt * dt)
    return s + np.maximum(ds, 0.0), np.maximum(v_new, 0.0)


def simulate(fleet: Fleet, lights: TrafficLights, parked: tuple[np.ndarray, np.ndarray, np.ndarray],
             s_init: np.ndarray, v_init: np.ndarray, warmup_ticks: int, scene_ticks: int) -> TrafficLog:
    """Step the fleet for ``warmup_ticks + scene_ticks`` ticks; log the scene ticks.

    Args:
        parked: (centre (P, 2), heading (P,), length (P,)) of static vehicles, obstacles only.
        s_init, v_init: (N,) start arc length and speed.
    """
    dt = 1.0 / TICK_RATE_HZ
    s = np.asarray(s_init, dtype=np.float64).copy()
    v = np.asarray(v_init, dtype=np.float64).copy()
    log_s, log_v, log_a = [], [], []
    for tick in range(warmup_ticks + scene_ticks):
        acc = accelerations(fleet, lights, parked, s, v, tick * dt)
        if tick >= warmup_ticks:
            log_s.append(s.copy())
            log_v.append(v.copy())
            log_a.append(acc.copy())
        s, v = ballistic(s, v, acc, dt)
    return TrafficLog(np.array(log_s), np.array(log_v), np.array(log_a))
