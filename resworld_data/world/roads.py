"""Road network of the synthetic world and its drivable-area / surface raster.

The network is a jittered grid of intersections ("nodes"). Neighbouring nodes are
joined by a road ("edge") whose centreline is a function of the coordinate along its
axis: straight for ``stub`` metres at each end (so roads meet at right angles and
crosswalks and stop lines sit on straight road), and in between an S-bend between the
two nodes' cross offsets plus an optional bow, so that segments are straight or curved.

Cross-section, from the centreline outwards (right-hand traffic, two lanes each way):
double yellow line, inner lane, dashed white divider, outer lane, solid white edge
line, parking shoulder, curb, sidewalk; grass and buildings beyond.

Everything is painted once into a uint8 raster of surface codes (``SURFACE_*``) at
``map_resolution_m``; the renderer samples it for ground colours and
``RoadMap.is_drivable`` answers "is this point drivable" from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import WorldConfig

# Surface codes. Painting takes the maximum code per cell, so the order matters:
# a road beats another road's sidewalk, and markings beat bare asphalt.
SURFACE_GRASS = 0
SURFACE_SIDEWALK = 1
SURFACE_CURB = 2
SURFACE_ROAD = 3
SURFACE_WHITE = 4  # lane lines, stop lines, crosswalks
SURFACE_YELLOW = 5  # centre double line
SURFACE_BUILDING = 6  # footprint of a building (painted explicitly, not by max)
SURFACE_NAMES = ("grass", "sidewalk", "curb", "road", "white_marking", "yellow_marking", "building")
DRIVABLE_SURFACES = (SURFACE_ROAD, SURFACE_WHITE, SURFACE_YELLOW)

# Turn codes match the driving-command encoding of resworld.geometry.command_from_future.
TURN_RIGHT, TURN_LEFT, TURN_STRAIGHT = 0, 1, 2
# Heading codes of travel along the grid axes, and their angles.
HEADING_CODES = {(0, 1): 0, (0, -1): 1, (1, 1): 2, (1, -1): 3}  # (axis, direction) -> code
HEADING_ANGLES = np.array([0.0, np.pi, np.pi / 2, -np.pi / 2])


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi


@dataclass(frozen=True)
class Edge:
    """A road between two nodes, parametrised by ``u``, the coordinate along its axis.

    ``axis`` 0 runs along global x (cross coordinate = y), 1 along global y (cross = x).
    ``u0 < u1`` are the along coordinates of ``start_node`` and ``end_node``, ``c0``/``c1``
    their cross coordinates. Lateral offsets ``d`` are positive to the left of +u.
    """

    index: int
    axis: int
    start_node: int
    end_node: int
    u0: float
    u1: float
    c0: float
    c1: float
    bow: float
    stub: float

    def cross(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline cross coordinate and its slope dc/du at along coordinates ``u``."""
        u = np.asarray(u, dtype=np.float64)
        span = (self.u1 - self.u0) - 2 * self.stub
        t = np.clip((u - self.u0 - self.stub) / span, 0.0, 1.0)
        c = self.c0 + (self.c1 - self.c0) * t * t * (3 - 2 * t) + self.bow * np.sin(np.pi * t) ** 2
        dc = ((self.c1 - self.c0) * 6 * t * (1 - t) + self.bow * np.pi * np.sin(2 * np.pi * t)) / span
        return c, dc

    def frame(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre points (..., 2), unit tangents along +u and left normals, global xy."""
        c, dc = self.cross(u)
        u = np.asarray(u, dtype=np.float64)
        norm = np.sqrt(1.0 + dc * dc)
        if self.axis == 0:
            centre = np.stack([u, c], axis=-1)
            tangent = np.stack([1.0 / norm, dc / norm], axis=-1)
        else:
            centre = np.stack([c, u], axis=-1)
            tangent = np.stack([dc / norm, 1.0 / norm], axis=-1)
        normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)
        return centre, tangent, normal

    def point(self, u: np.ndarray, d: np.ndarray | float) -> np.ndarray:
        """Global xy of the point ``d`` metres left of the centreline at ``u``."""
        centre, _, normal = self.frame(u)
        return centre + np.asarray(d, dtype=np.float64)[..., None] * normal

    def nodes_of(self, direction: int) -> tuple[int, int]:
        """(from, to) node of a traversal in ``direction`` (+1 along +u)."""
        return (self.start_node, self.end_node) if direction > 0 else (self.end_node, self.start_node)


class RoadMap:
    """Nodes, edges and the surface raster of one world.

    Args:
        config: the world configuration (grid, cross-section, raster resolution).
        rng: generator for node spacing, jitter and bows; consumed in a fixed order.
    """

    def __init__(self, config: WorldConfig, rng: np.random.Generator) -> None:
        self.config = config
        nx, ny = config.grid_size
        if nx < 2 or ny < 2:
            raise ValueError(f"grid_size must be at least (2, 2), got {config.grid_size}")
        lw = config.lane_width_m
        self.lane_width = lw
        self.road_half_width = 2 * lw + config.shoulder_width_m  # centre to curb
        self.curb_width = 0.2
        self.sidewalk_outer = self.road_half_width + config.sidewalk_width_m
        self.crosswalk = (self.road_half_width + 0.5, self.road_half_width + 3.0)  # from node centre
        self.stop_line = self.road_half_width + 3.5  # lanes end / start here, from node centre
        stub = self.stop_line + 2.0

        lo, hi = config.block_length_m
        xs = np.concatenate([[0.0], np.cumsum(rng.uniform(lo, hi, nx - 1))])
        ys = np.concatenate([[0.0], np.cumsum(rng.uniform(lo, hi, ny - 1))])
        jitter = rng.uniform(-config.node_jitter_m, config.node_jitter_m, (ny, nx, 2))
        # node id = i + nx * j for grid column i (x) and row j (y)
        gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
        self.nodes = np.stack([gx + jitter[..., 0], gy + jitter[..., 1]], axis=-1).reshape(-1, 2)
        self.grid_shape = (nx, ny)

        edges: list[Edge] = []
        for axis in (0, 1):
            for j in range(ny if axis == 0 else ny - 1):
                for i in range(nx - 1 if axis == 0 else nx):
                    a = i + nx * j
                    b = (i + 1 + nx * j) if axis == 0 else (i + nx * (j + 1))
                    pa, pb = self.nodes[a], self.nodes[b]
                    bowed = rng.random() < config.curved_fraction
                    bow = rng.uniform(-config.max_bow_m, config.max_bow_m) if bowed else 0.0
                    edges.append(
                        Edge(len(edges), axis, a, b, float(pa[axis]), float(pb[axis]),
                             float(pa[1 - axis]), float(pb[1 - axis]), float(bow), stub)
                    )
        self.edges = edges
        # per node: edges leaving it, as (edge index, direction)
        self._exits: list[list[tuple[int, int]]] = [[] for _ in range(len(self.nodes))]
        for e in edges:
            self._exits[e.start_node].append((e.index, 1))
            self._exits[e.end_node].append((e.index, -1))

        res = config.map_resolution_m
        self.resolution = res
        self.origin = self.nodes.min(axis=0) - config.map_margin_m
        extent = self.nodes.max(axis=0) + config.map_margin_m - self.origin
        cols, rows = np.ceil(extent / res).astype(int)
        self.surface = np.zeros((rows, cols), dtype=np.uint8)  # [row = y, col = x]
        for e in edges:
            self._paint_edge(e)

    # ------------------------------------------------------------------ queries

    def cell_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raster (row, col) of points (..., 2) and whether they fall inside the raster."""
        xy = np.asarray(xy)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
        rows, cols = self.surface.shape
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        return np.clip(row, 0, rows - 1), np.clip(col, 0, cols - 1), inside

    def surface_at(self, xy: np.ndarray) -> np.ndarray:
        """Surface code (``SURFACE_*``) at global points (..., 2); grass off the raster."""
        row, col, inside = self.cell_index(xy)
        return np.where(inside, self.surface[row, col], SURFACE_GRASS).astype(np.uint8)

    def is_drivable(self, xy: np.ndarray) -> np.ndarray:
        """Whether global points (..., 2) lie on road (lanes, markings, shoulder, junctions)."""
        return np.isin(self.surface_at(xy), DRIVABLE_SURFACES)

    def exits(self, node: int) -> list[tuple[int, int]]:
        """Traversals (edge index, direction) that leave ``node``."""
        return list(self._exits[node])

    def lane_offset(self, lane: int) -> float:
        """Distance of lane ``lane`` (0 inner, 1 outer) from the centreline, metres."""
        return self.lane_width * (lane + 0.5)

    def lane_points(self, edge: int, direction: int, lane_in: int, lane_out: int,
                    step_m: float = 0.25) -> np.ndarray:
        """Lane centre (K, 2) from stop line to stop line along a traversal.

        When ``lane_in != lane_out`` the path changes lane (smoothstep over up to 40 m
        in the middle of the segment), so that a route can reach the turning lane.
        """
        e = self.edges[edge]
        ua, ub = e.u0 + self.stop_line, e.u1 - self.stop_line
        n = max(int(np.ceil((ub - ua) / step_m)) + 1, 2)
        u = np.linspace(ua, ub, n)
        if direction < 0:
            u = u[::-1]
        f = np.linspace(0.0, 1.0, n)
        window = min(40.0, 0.7 * (ub - ua)) / (ub - ua)
        g = np.clip((f - (0.5 - window / 2)) / window, 0.0, 1.0)
        g = g * g * (3 - 2 * g)
        off = self.lane_offset(lane_in) + (self.lane_offset(lane_out) - self.lane_offset(lane_in)) * g
        return e.point(u, -direction * off)  # lanes lie right of the travel direction

    def lane_start(self, edge: int, direction: int, lane: int) -> np.ndarray:
        """First point of a lane of a traversal (at the stop line of its from-node)."""
        e = self.edges[edge]
        u = e.u0 + self.stop_line if direction > 0 else e.u1 - self.stop_line
        return e.point(np.array(u), -direction * self.lane_offset(lane))

    # ------------------------------------------------------------------ painting

    def _paint_edge(self, e: Edge) -> None:
        """Paint one road's asphalt, markings, curbs and sidewalks (max with the raster)."""
        res = self.resolution
        pad = self.sidewalk_outer + 2 * res
        # cell centres along the road axis, and the centreline there
        a_lo = int(np.floor((e.u0 - pad - self.origin[e.axis]) / res))
        a_hi = int(np.ceil((e.u1 + pad - self.origin[e.axis]) / res))
        along_idx = np.arange(a_lo, a_hi)
        u = self.origin[e.axis] + (along_idx + 0.5) * res
        c, dc = e.cross(u)
        c_lo = int(np.floor((c.min() - pad - self.origin[1 - e.axis]) / res))
        c_hi = int(np.ceil((c.max() + pad - self.origin[1 - e.axis]) / res))
        cross_idx = np.arange(c_lo, c_hi)
        cc = (self.origin[1 - e.axis] + (cross_idx + 0.5) * res).astype(np.float32)

        cos = (1.0 / np.sqrt(1.0 + dc * dc)).astype(np.float32)[:, None]
        # signed lateral offset, left of +u (for axis 1, +u = +y and left = -x)
        sign = 1.0 if e.axis == 0 else -1.0
        d = sign * (cc[None, :] - c.astype(np.float32)[:, None]) * cos  # (nu, nc)
        a = np.abs(d)
        overshoot = np.maximum(0.0, np.maximum(e.u0 - u, u - e.u1)).astype(np.float32)[:, None]
        dist = np.maximum(a, overshoot)  # square end caps at dead ends and corners

        cls = np.zeros(d.shape, dtype=np.uint8)
        cls[dist <= self.sidewalk_outer] = SURFACE_SIDEWALK
        cls[dist <= self.road_half_width + self.curb_width] = SURFACE_CURB
        cls[dist <= self.road_half_width] = SURFACE_ROAD

        lw = self.lane_width
        half_line = 0.075  # markings are 0.15 m wide
        dn0 = (u - e.u0)[:, None]
        dn1 = (e.u1 - u)[:, None]
        s = np.cumsum(np.sqrt(1.0 + dc * dc)) * res  # arc length, for the dash pattern
        interior = (dn0 > self.stop_line + 0.4) & (dn1 > self.stop_line + 0.4)
        dashed = (np.abs(a - lw) <= half_line) & (np.mod(s, 9.0) < 3.0)[:, None]
        edge_line = np.abs(a - 2 * lw) <= half_line
        white = interior & (dashed | edge_line)
        near = np.minimum(dn0, dn1)
        crosswalk = ((near >= self.crosswalk[0]) & (near <= self.crosswalk[1])
                     & (a <= self.road_half_width - 0.5) & (np.mod(d + 50.0, 1.2) < 0.6))
        stop = self.stop_line
        stop_bar = (((dn1 >= stop) & (dn1 <= stop + 0.4) & (d <= -0.3) & (d >= -2 * lw))
                    | ((dn0 >= stop) & (dn0 <= stop + 0.4) & (d >= 0.3) & (d <= 2 * lw)))
        cls[white | crosswalk | stop_bar] = SURFACE_WHITE
        cls[interior & (a >= 0.1) & (a <= 0.25)] = SURFACE_YELLOW

        if e.axis == 0:  # raster rows = y = cross, cols = x = along
            rows, cols, block = cross_idx, along_idx, cls.T
        else:
            rows, cols, block = along_idx, cross_idx, cls
        self._max_into(rows, cols, block)

    def _max_into(self, rows: np.ndarray, cols: np.ndarray, block: np.ndarray) -> None:
        """``surface[rows, cols] = max(surface, block)`` on the part inside the raster."""
        nr, nc = self.surface.shape
        r_ok = (rows >= 0) & (rows < nr)
        c_ok = (cols >= 0) & (cols < nc)
        r0, r1 = rows[r_ok][0], rows[r_ok][-1] + 1
        c0, c1 = cols[c_ok][0], cols[c_ok][-1] + 1
        target = self.surface[r0:r1, c0:c1]
        np.maximum(target, block[np.ix_(r_ok, c_ok)], out=target)

    def rect_is_clear(self, centre: np.ndarray, heading: float, length: float, width: float,
                      allowed: tuple[int, ...] = (SURFACE_GRASS,), step_m: float = 0.5) -> bool:
        """Whether an oriented rectangle covers only ``allowed`` surfaces (sampled)."""
        nl = max(int(np.ceil(length / step_m)) + 1, 2)
        nw = max(int(np.ceil(width / step_m)) + 1, 2)
        gl, gw = np.meshgrid(np.linspace(-length / 2, length / 2, nl), np.linspace(-width / 2, width / 2, nw))
        cos, sin = np.cos(heading), np.sin(heading)
        pts = np.stack([centre[0] + gl * cos - gw * sin, centre[1] + gl * sin + gw * cos], axis=-1)
        row, col, inside = self.cell_index(pts)
        return bool(np.all(inside) and np.all(np.isin(self.surface[row, col], allowed)))

    def paint_rect(self, centre: np.ndarray, heading: float, length: float, width: float, code: int) -> None:
        """Set every cell whose centre lies in an oriented rectangle to ``code``."""
        res = self.resolution
        r = 0.5 * np.hypot(length, width)
        lo = self.cell_index(np.asarray(centre) - r)
        hi = self.cell_index(np.asarray(centre) + r)
        rows = np.arange(lo[0], hi[0] + 1)
        cols = np.arange(lo[1], hi[1] + 1)
        x = self.origin[0] + (cols + 0.5) * res - centre[0]
        y = self.origin[1] + (rows + 0.5) * res - centre[1]
        cos, sin = np.cos(heading), np.sin(heading)
        lon = x[None, :] * cos + y[:, None] * sin
        lat = -x[None, :] * sin + y[:, None] * cos
        inside = (np.abs(lon) <= length / 2) & (np.abs(lat) <= width / 2)
        block = self.surface[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        block[inside] = code
