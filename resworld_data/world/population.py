"""What stands and walks in the world: buildings, parked vehicles, pedestrians.

All placement is seeded and draws a fixed number of random values per slot, so the
same seed gives the same world. Boxes are described by their footprint centre
(global xy, on the ground), heading (radians, length axis from global +x), size
(length, width, height in metres) and a base colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import WorldConfig
from .roads import SURFACE_BUILDING, SURFACE_GRASS, RoadMap

AGENT_VEHICLE = 0
AGENT_PEDESTRIAN = 1
AGENT_CLASS_NAMES = ("vehicle", "pedestrian")

# Render styles: how a box's faces are textured.
STYLE_VEHICLE, STYLE_PEDESTRIAN, STYLE_BUILDING = 0, 1, 2

# name, probability, length, width, height ranges (m)
VEHICLE_TYPES = (
    ("car", 0.55, (4.2, 4.8), (1.78, 1.95), (1.42, 1.65)),
    ("suv", 0.25, (4.6, 5.1), (1.90, 2.05), (1.70, 1.90)),
    ("van", 0.10, (5.0, 6.0), (2.00, 2.20), (2.00, 2.60)),
    ("truck", 0.06, (7.0, 10.0), (2.40, 2.60), (2.80, 3.60)),
    ("bus", 0.04, (11.0, 12.5), (2.50, 2.60), (3.00, 3.30)),
)
VEHICLE_COLOURS = np.array(
    [[235, 235, 232], [25, 25, 28], [165, 168, 172], [95, 98, 104], [170, 30, 35],
     [30, 60, 140], [20, 35, 70], [40, 90, 55], [200, 185, 150], [220, 200, 40]], dtype=np.uint8)
VEHICLE_COLOUR_P = np.array([0.22, 0.2, 0.16, 0.14, 0.08, 0.07, 0.05, 0.03, 0.03, 0.02])
BUILDING_COLOURS = np.array(
    [[190, 175, 150], [160, 85, 65], [140, 140, 138], [205, 200, 190], [120, 110, 100],
     [175, 160, 130], [100, 105, 115]], dtype=np.uint8)


@dataclass(frozen=True)
class Boxes:
    """Static or per-tick boxes standing on the ground (all arrays share the first axis)."""

    centre: np.ndarray  # (B, 2) global xy of the footprint centre
    heading: np.ndarray  # (B,) radians
    size: np.ndarray  # (B, 3) length, width, height, metres
    colour: np.ndarray  # (B, 3) uint8 base colour
    style: np.ndarray  # (B,) int8 STYLE_*

    def __len__(self) -> int:
        return len(self.heading)

    @staticmethod
    def concat(parts: list["Boxes"]) -> "Boxes":
        return Boxes(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                       ("centre", "heading", "size", "colour", "style")))


def sample_vehicle_sizes(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) length, width, height from ``VEHICLE_TYPES``."""
    probs = np.array([t[1] for t in VEHICLE_TYPES])
    kind = rng.choice(len(VEHICLE_TYPES), size=n, p=probs / probs.sum())
    u = rng.random((n, 3))
    lo = np.array([[t[2][0], t[3][0], t[4][0]] for t in VEHICLE_TYPES])[kind]
    hi = np.array([[t[2][1], t[3][1], t[4][1]] for t in VEHICLE_TYPES])[kind]
    return lo + u * (hi - lo)


def sample_vehicle_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) uint8 car paint colours, with a little per-vehicle variation."""
    idx = rng.choice(len(VEHICLE_COLOURS), size=n, p=VEHICLE_COLOUR_P)
    jitter = rng.integers(-12, 13, (n, 3))
    return np.clip(VEHICLE_COLOURS[idx].astype(np.int64) + jitter, 0, 255).astype(np.uint8)


def place_buildings(road_map: RoadMap, rng: np.random.Generator, fill: float) -> Boxes:
    """Buildings along both sides of every road, set back from the sidewalk.

    A building is kept only if its footprint (plus 0.5 m) lies on grass; accepted
    footprints are painted into the raster so that later ones cannot overlap them.
    """
    centres, headings, sizes, colours = [], [], [], []
    outer = road_map.sidewalk_outer
    for e in road_map.edges:
        for side in (1.0, -1.0):
            u = e.u0 + road_map.stop_line + 3.0
            while u < e.u1 - road_map.stop_line - 3.0:
                frontage, gap, depth, height, setback, fill_draw, tall = rng.random(7)
                frontage = 10.0 + 16.0 * frontage
                gap = 1.0 + 5.0 * gap
                depth = 10.0 + 14.0 * depth
                height = 5.0 + 17.0 * height if tall > 0.1 else 25.0 + 15.0 * height
                setback = 0.5 + 3.5 * setback
                colour = BUILDING_COLOURS[rng.integers(len(BUILDING_COLOURS))]
                uc = u + frontage / 2
                if uc + frontage / 2 < e.u1 - road_map.stop_line and fill_draw < fill:
                    _, tangent, _ = e.frame(np.array(uc))
                    centre = e.point(np.array(uc), side * (outer + setback + depth / 2))
                    heading = float(np.arctan2(tangent[1], tangent[0]))
                    if road_map.rect_is_clear(centre, heading, frontage + 1.0, depth + 1.0, (SURFACE_GRASS,)):
                        road_map.paint_rect(centre, heading, frontage, depth, SURFACE_BUILDING)
                        centres.append(centre)
                        headings.append(heading)
                        sizes.append((frontage, depth, height))
                        colours.append(colour)
                u += frontage + gap
    n = len(centres)
    return Boxes(
        centre=np.array(centres, dtype=np.float64).reshape(n, 2),
        heading=np.array(headings, dtype=np.float64),
        size=np.array(sizes, dtype=np.float64).reshape(n, 3),
        colour=np.array(colours, dtype=np.uint8).reshape(n, 3),
        style=np.full(n, STYLE_BUILDING, dtype=np.int8),
    )


def place_parked(road_map: RoadMap, rng: np.random.Generator, count: int) -> Boxes:
    """Parked vehicles in the shoulders, facing the direction of travel of their side."""
    sizes = sample_vehicle_sizes(rng, count)
    sizes[:, 0] = np.minimum(sizes[:, 0], 6.0)  # no buses or trucks at the curb
    colours = sample_vehicle_colours(rng, count)
    centres, headings, kept = [], [], []
    edge_line = 2 * road_map.lane_width
    for k in range(count):
        e = road_map.edges[int(rng.integers(len(road_map.edges)))]
        direction = 1 if rng.random() < 0.5 else -1
        margin = road_map.stop_line + 8.0
        u = rng.uniform(e.u0 + margin, e.u1 - margin)
        d = -direction * (edge_line + 0.35 + sizes[k, 1] / 2)
        centre = e.point(np.array(u), np.array(d))
        _, tangent, _ = e.frame(np.array(u))
        heading = float(np.arctan2(tangent[1], tangent[0])) + (0.0 if direction > 0 else np.pi)
        if all(np.linalg.norm(centre - c) > 7.0 for c in centres):
            centres.append(centre)
            headings.append(heading)
            kept.append(k)
    n = len(kept)
    return Boxes(
        centre=np.array(centres, dtype=np.float64).reshape(n, 2),
        heading=np.array(headings, dtype=np.float64),
        size=sizes[kept].reshape(n, 3),
        colour=colours[kept].reshape(n, 3),
        style=np.full(n, STYLE_VEHICLE, dtype=np.int8),
    )


@dataclass(frozen=True)
class Pedestrians:
    """Pedestrians pacing up and down a sidewalk (closed form in time).

    Each walks between ``u_lo`` and ``u_hi`` on one side of one road, turning round at
    the ends; standing ones (speed 0) keep a fixed facing.
    """

    edge: np.ndarray  # (P,) int
    lateral: np.ndarray  # (P,) offset left of +u, metres
    u_lo: np.ndarray
    u_hi: np.ndarray
    u_start: np.ndarray
    speed: np.ndarray  # (P,) m/s along the sidewalk, 0 = standing
    facing: np.ndarray  # (P,) radians relative to the road tangent, for standing ones
    size: np.ndarray  # (P, 3)
    colour: np.ndarray  # (P, 3) uint8 shirt colour

    @staticmethod
    def generate(road_map: RoadMap, rng: np.random.Generator, config: WorldConfig) -> "Pedestrians":
        n = config.num_pedestrians
        edge = rng.integers(len(road_map.edges), size=n)
        side = np.where(rng.random(n) < 0.5, 1.0, -1.0)
        mid = road_map.road_half_width + road_map.curb_width + config.sidewalk_width_m / 2
        lateral = side * (mid + rng.uniform(-0.8, 0.8, n))
        u0 = np.array([road_map.edges[i].u0 for i in edge]) + road_map.stop_line
        u1 = np.array([road_map.edges[i].u1 for i in edge]) - road_map.stop_line
        u_start = rng.uniform(u0, u1)
        lo, hi = config.pedestrian_speed_mps
        speed = rng.uniform(lo, hi, n) * np.where(rng.random(n) < 0.5, 1.0, -1.0)
        speed[rng.random(n) < config.standing_pedestrian_fraction] = 0.0
        facing = rng.uniform(-np.pi, np.pi, n)
        size = np.stack([rng.uniform(0.5, 0.75, n), rng.uniform(0.5, 0.7, n), rng.uniform(1.55, 1.92, n)], axis=-1)
        colour = rng.integers(30, 230, (n, 3)).astype(np.uint8)
        return Pedestrians(edge, lateral, u0, u1, u_start, speed, facing, size, colour)

    def trajectories(self, road_map: RoadMap, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (T, P, 2) and headings (T, P) at ``times_s`` (T,)."""
        t = np.asarray(times_s, dtype=np.float64)[:, None]
        span = self.u_hi - self.u_lo
        p = np.mod(self.u_start - self.u_lo + np.abs(self.speed) * t, 2 * span)
        forward = p < span
        u = self.u_lo + np.where(forward, p, 2 * span - p)
        moving_plus = forward == (self.speed >= 0)
        u = np.where(self.speed >= 0, u, self.u_lo + self.u_hi - u)  # walkers with v<0 start the other way
        xy = np.zeros(u.shape + (2,))
        heading = np.zeros(u.shape)
        for k in np.unique(self.edge):
            m = self.edge == k
            e = road_map.edges[int(k)]
            _, tangent, _ = e.frame(u[:, m])
            xy[:, m] = e.point(u[:, m], np.broadcast_to(self.lateral[m], u[:, m].shape))
            along = np.arctan2(tangent[..., 1], tangent[..., 0])
            walk = along + np.where(moving_plus[:, m], 0.0, np.pi)
            heading[:, m] = np.where(self.speed[m] == 0.0, along + self.facing[m], walk)
        return xy, heading

    def boxes(self, xy: np.ndarray, heading: np.ndarray) -> Boxes:
        return Boxes(xy, heading, self.size, self.colour, np.full(len(heading), STYLE_PEDESTRIAN, dtype=np.int8))
