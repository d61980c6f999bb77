"""Open-loop planning metrics: L2 and box collision rate, UniAD and VAD styles.

Follows the reference's section 8 (numpy only, no torch):

* Trajectories: cumulative waypoints (6, 2) in the planning frame (x right,
  y forward), steps at 0.5 ... 3.0 s; horizon k s uses steps 1..2k.
* L2: ``d_t = ||pred_t - gt_t||``. VAD style ("AVG") = mean of d over steps up to
  the horizon; UniAD style ("MAX"/STP3-final) = d at the horizon's last step.
* Occupancy: 200 x 200 cells of 0.5 m over [-50, 50]^2 in the planning frame,
  column = 2x + 100, row = -2y + 100; future agent boxes (vehicles and
  pedestrians) are filled into one layer per step.
* Ego box: the released 32-cell footprint (4.084 m x 1.85 m centred 0.5 m ahead,
  never rotated): forward indices 97..104, lateral 98..101; a point (x, y) tests
  rows ``round(200 - (2y + rr))`` and columns ``round(2x + cc)``, clipped.
* Collision at step t counts only if the GT trajectory does not collide there;
  such steps stay in the denominators (released behaviour).
* "avg" = mean of the 1, 2 and 3 s values. Only samples whose whole future is
  valid count.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRID = 200
CELL = 0.5
HORIZONS = (1, 2, 3)  # seconds
EGO_ROWS = np.arange(97, 105)  # forward indices of the released ego raster
EGO_COLS = np.arange(98, 102)  # lateral indices
_EGO_RR, _EGO_CC = [a.reshape(-1) for a in np.meshgrid(EGO_ROWS, EGO_COLS, indexing="ij")]


def box_corners(x: float, y: float, length: float, width: float, heading: float) -> np.ndarray:
    """Corners (4, 2) of a box in the planning frame; heading = angle of its length axis from +x."""
    c, s = np.cos(heading), np.sin(heading)
    along = np.array([c, s]) * (length / 2)
    across = np.array([-s, c]) * (width / 2)
    centre = np.array([x, y])
    return np.stack([centre + along + across, centre - along + across, centre - along - across, centre + along - across])


def to_cells(points: np.ndarray) -> np.ndarray:
    """Planning-frame points (..., 2) -> (column, row) float cell coordinates."""
    return np.stack([points[..., 0] / CELL + GRID / 2, -points[..., 1] / CELL + GRID / 2], -1)


def fill_convex(layer: np.ndarray, corners_cells: np.ndarray) -> None:
    """Mark cells whose integer (column, row) lies inside the rounded convex polygon (inclusive)."""
    poly = np.round(corners_cells).astype(np.int64)
    c0, r0 = np.maximum(poly.min(0), 0)
    c1, r1 = np.minimum(poly.max(0), GRID - 1)
    if c0 > c1 or r0 > r1:
        return
    cols, rows = np.meshgrid(np.arange(c0, c1 + 1), np.arange(r0, r1 + 1))
    inside_pos = np.ones_like(cols, dtype=bool)
    inside_neg = np.ones_like(cols, dtype=bool)
    for i in range(len(poly)):
        (ax, ay), (bx, by) = poly[i], poly[(i + 1) % len(poly)]
        cross = (bx - ax) * (rows - ay) - (by - ay) * (cols - ax)
        inside_pos &= cross >= 0
        inside_neg &= cross <= 0
    inside = inside_pos | inside_neg
    layer[rows[inside], cols[inside]] = True


def occupancy(boxes: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Future agent boxes (S, A, 5) [x, y, length, width, heading] + valid (S, A) -> (S, 200, 200) bool."""
    steps = boxes.shape[0]
    occ = np.zeros((steps, GRID, GRID), dtype=bool)
    for t in range(steps):
        for a in np.flatnonzero(valid[t]):
            fill_convex(occ[t], to_cells(box_corners(*boxes[t, a])))
    return occ


def collides(waypoints: np.ndarray, occ: np.ndarray) -> np.ndarray:
    """Per step: does the released ego footprint at each waypoint (S, 2) hit occ (S, 200, 200)?"""
    out = np.zeros(len(waypoints), dtype=bool)
    for t, (x, y) in enumerate(waypoints):
        rows = np.clip(np.round(GRID - (2 * y + _EGO_RR)), 0, GRID - 1).astype(np.int64)
        cols = np.clip(np.round(2 * x + _EGO_CC), 0, GRID - 1).astype(np.int64)
        out[t] = bool(occ[t, rows, cols].any())
    return out


@dataclass
class SampleMetrics:
    """One sample's per-horizon values, both styles."""

    l2_vad: dict[int, float]
    l2_uniad: dict[int, float]
    col_vad: dict[int, float]
    col_uniad: dict[int, float]


def sample_metrics(pred: np.ndarray, gt: np.ndarray, occ: np.ndarray) -> SampleMetrics:
    """pred, gt: cumulative waypoints (6, 2); occ: (6, 200, 200)."""
    dist = np.linalg.norm(pred - gt, axis=-1)
    hit = collides(pred, occ) & ~collides(gt, occ)
    out = SampleMetrics({}, {}, {}, {})
    for k in HORIZONS:
        n = 2 * k
        out.l2_vad[k] = float(dist[:n].mean())
        out.l2_uniad[k] = float(dist[n - 1])
        out.col_vad[k] = float(hit[:n].mean())
        out.col_uniad[k] = float(hit[n - 1])
    return out


@dataclass
class MetricAccumulator:
    """Sums per-sample metrics; ``table()`` gives dataset means (L2 in m, collision in %)."""

    samples: int = 0
    sums: dict[str, dict[int, float]] = field(
        default_factory=lambda: {k: {h: 0.0 for h in HORIZONS} for k in ("l2_vad", "l2_uniad", "col_vad", "col_uniad")}
    )

    def add(self, pred: np.ndarray, gt: np.ndarray, occ: np.ndarray) -> SampleMetrics:
        m = sample_metrics(pred, gt, occ)
        for name in self.sums:
            for h, v in getattr(m, name).items():
                self.sums[name][h] += v
        self.samples += 1
        return m

    def rows(self, method: str) -> list[dict]:
        """Rows in the eval JSON layout, one per style."""
        n = max(self.samples, 1)
        out = []
        for style in ("uniad", "vad"):
            l2 = {f"{h}s": self.sums[f"l2_{style}"][h] / n for h in HORIZONS}
            col = {f"{h}s": 100.0 * self.sums[f"col_{style}"][h] / n for h in HORIZONS}
            l2["avg"] = float(np.mean(list(l2.values())))
            col["avg"] = float(np.mean(list(col.values())))
            out.append({"method": method, "style": style, "l2": l2, "collision": col})
        return out


def cumulative(offsets: np.ndarray) -> np.ndarray:
    """Per-step offsets (..., S, 2) -> cumulative waypoints."""
    return np.cumsum(np.asarray(offsets, dtype=np.float64), axis=-2)


def constant_velocity_offsets(can_bus: np.ndarray, steps: int = 6, step_s: float = 0.5) -> np.ndarray:
    """Baseline: keep the current ego velocity (CAN-bus [13:15], ego axes) -> per-step offsets."""
    vx, vy = float(can_bus[13]), float(can_bus[14])
    step = np.array([-vy, vx]) * step_s  # ego (forward, left) -> planning (right, forward)
    return np.repeat(step[None], steps, 0)
