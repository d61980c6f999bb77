"""Routes through the road network: lane-keeping paths with turns at intersections.

A route is one polyline, resampled every ``ROUTE_STEP_M`` metres, that a vehicle's
reference point follows: lane centre from stop line to stop line on each road
(changing lane mid-block when the next turn needs the other lane), and a cubic Bezier
connector through each intersection. Left turns leave from and arrive in the inner
lane, right turns use the outer lane, straight on keeps (mostly) the lane.

Each intersection crossing is recorded as an event (stop-line and exit arc length,
node, approach heading, turn) for traffic lights and left-turn yielding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .roads import HEADING_ANGLES, HEADING_CODES, TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, RoadMap, wrap_angle

ROUTE_STEP_M = 0.5
TURN_WEIGHTS = {TURN_STRAIGHT: 0.5, TURN_LEFT: 0.25, TURN_RIGHT: 0.25}


@dataclass(frozen=True)
class Route:
    """A path with arc-length parametrisation (``s`` = metres from its first point).

    Attributes:
        xy: (K, 2) global positions every ``ROUTE_STEP_M`` metres.
        heading: (K,) unwrapped heading of travel, radians (global frame, from +x).
        curvature: (K,) signed curvature, 1/m (positive = turning left).
        event_s_stop, event_s_exit: (E,) arc length of each intersection's stop line and
            of the end of its connector.
        event_node, event_approach, event_turn: (E,) node id, heading code on arrival
            (``roads.HEADING_CODES``) and turn (``TURN_*``).
    """

    xy: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    event_s_stop: np.ndarray
    event_s_exit: np.ndarray
    event_node: np.ndarray
    event_approach: np.ndarray
    event_turn: np.ndarray

    @property
    def length(self) -> float:
        return (len(self.xy) - 1) * ROUTE_STEP_M

    def pose_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position (..., 2) and heading (...) at arc lengths ``s`` (clamped to the route)."""
        f = np.clip(np.asarray(s, dtype=np.float64) / ROUTE_STEP_M, 0.0, len(self.xy) - 1.000001)
        i = np.floor(f).astype(np.int64)
        w = f - i
        xy = self.xy[i] * (1 - w)[..., None] + self.xy[i + 1] * w[..., None]
        heading = self.heading[i] * (1 - w) + self.heading[i + 1] * w
        return xy, heading


def _bezier(p0: np.ndarray, h0: np.ndarray, p3: np.ndarray, h3: np.ndarray, turn: int, n: int = 48) -> np.ndarray:
    """Cubic Bezier from p0 (unit direction h0) to p3 (direction h3)."""
    chord = float(np.linalg.norm(p3 - p0))
    # quarter-circle approximation for turns; a third of the chord for straight on
    k = 0.5523 * chord / np.sqrt(2.0) if turn != TURN_STRAIGHT else chord / 3.0
    p1, p2 = p0 + k * h0, p3 - k * h3
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3


def _turn_of(approach: int, departure: int) -> int | None:
    """Turn code from arrival and departure heading codes; None for a U-turn."""
    delta = float(wrap_angle(HEADING_ANGLES[departure] - HEADING_ANGLES[approach]))
    if abs(delta) < 0.1:
        return TURN_STRAIGHT
    if abs(abs(delta) - np.pi / 2) < 0.1:
        return TURN_LEFT if delta > 0 else TURN_RIGHT
    return None


def build_route(road_map: RoadMap, rng: np.random.Generator, edge: int, direction: int, lane: int,
                min_length_m: float) -> Route:
    """A random route starting at the stop line where a traversal's ``lane`` begins.

    Turns are drawn with ``TURN_WEIGHTS`` among the exits of each node (no U-turns),
    until the route is at least ``min_length_m`` long; it always ends on a road.
    """
    pieces: list[np.ndarray] = []
    marks: list[tuple[int, int, int, int, int]] = []  # (stop idx, exit idx, node, approach, turn)
    count = 0
    e, d, lane_in = edge, direction, lane
    length = 0.0
    while True:
        approach = HEADING_CODES[(road_map.edges[e].axis, d)]
        node = road_map.edges[e].nodes_of(d)[1]
        options = []
        for e2, d2 in road_map.exits(node):
            turn = _turn_of(approach, HEADING_CODES[(road_map.edges[e2].axis, d2)])
            if turn is not None and e2 != e:
                options.append((e2, d2, turn))
        weights = np.array([TURN_WEIGHTS[t] for _, _, t in options])
        e2, d2, turn = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        keep = rng.random() < 0.75
        lane_out = {TURN_LEFT: 0, TURN_RIGHT: 1}.get(turn, lane_in if keep else 1 - lane_in)

        lane_pts = road_map.lane_points(e, d, lane_in, lane_out)
        pieces.append(lane_pts)
        count += len(lane_pts)
        length += float(np.sum(np.linalg.norm(np.diff(lane_pts, axis=0), axis=1)))
        if length >= min_length_m:
            break
        stop_idx = count - 1
        start2 = road_map.lane_start(e2, d2, lane_out)
        h0 = np.array([np.cos(HEADING_ANGLES[approach]), np.sin(HEADING_ANGLES[approach])])
        dep = HEADING_CODES[(road_map.edges[e2].axis, d2)]
        h3 = np.array([np.cos(HEADING_ANGLES[dep]), np.sin(HEADING_ANGLES[dep])])
        conn = _bezier(lane_pts[-1], h0, start2, h3, turn)[1:-1]
        pieces.append(conn)
        count += len(conn)
        marks.append((stop_idx, count, node, approach, turn))  # exit = first point of next lane
        e, d, lane_in = e2, d2, lane_out

    pts = np.concatenate(pieces)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    pts = pts[keep]
    index_map = np.cumsum(keep) - 1  # old point index -> index among kept points
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s = np.arange(0.0, cum[-1], ROUTE_STEP_M)
    xy = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=-1)
    grad = np.gradient(xy, axis=0)
    heading = np.unwrap(np.arctan2(grad[:, 1], grad[:, 0]))
    kappa = np.gradient(heading) / ROUTE_STEP_M
    kernel = np.ones(5) / 5.0  # 2.5 m moving average: the Bezier joints are not C2
    kappa = np.convolve(np.pad(kappa, 2, mode="edge"), kernel, mode="valid")
    marks_arr = np.array(marks, dtype=np.int64).reshape(-1, 5)
    return Route(
        xy=xy,
        heading=heading,
        curvature=kappa,
        event_s_stop=cum[index_map[marks_arr[:, 0]]],
        event_s_exit=cum[index_map[np.minimum(marks_arr[:, 1], len(keep) - 1)]],
        event_node=marks_arr[:, 2],
        event_approach=marks_arr[:, 3],
        event_turn=marks_arr[:, 4],
    )
