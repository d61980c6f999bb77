"""Planning metrics against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from model.metrics import (
    GRID,
    MetricAccumulator,
    collides,
    constant_velocity_offsets,
    fill_convex,
    occupancy,
    sample_metrics,
    to_cells,
    box_corners,
)

STRAIGHT = np.stack([np.zeros(6), 5.0 * np.arange(1, 7)], -1)  # 10 m/s straight ahead


def test_l2_styles():
    gt = STRAIGHT
    pred = gt + np.stack([0.1 * np.arange(1, 7), np.zeros(6)], -1)  # d_t = 0.1 t
    m = sample_metrics(pred, gt, np.zeros((6, GRID, GRID), bool))
    assert m.l2_vad[1] == pytest.approx(0.15)  # mean(0.1, 0.2)
    assert m.l2_uniad[1] == pytest.approx(0.2)
    assert m.l2_vad[3] == pytest.approx(0.35)  # mean(0.1..0.6)
    assert m.l2_uniad[3] == pytest.approx(0.6)


def test_box_fill_geometry():
    layer = np.zeros((GRID, GRID), bool)
    fill_convex(layer, to_cells(box_corners(0.0, 10.0, 2.0, 1.0, 0.0)))  # 2 m along x, 1 m along y
    rows, cols = np.nonzero(layer)
    assert (rows.min(), rows.max()) == (79, 81)  # row = -2y + 100, y in [9.5, 10.5]
    assert (cols.min(), cols.max()) == (98, 102)  # col = 2x + 100, x in [-1, 1]
    assert layer.sum() == 15
    rotated = np.zeros((GRID, GRID), bool)
    fill_convex(rotated, to_cells(box_corners(0.0, 10.0, 2.0, 1.0, np.pi / 2)))  # now 2 m along y
    rows, cols = np.nonzero(rotated)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (78, 82, 99, 101)


def test_ego_footprint():
    occ = np.zeros((1, GRID, GRID), bool)
    occ[0, 100, 100] = True  # 0 m ahead, 0 m lateral
    assert collides(np.array([[0.0, 0.0]]), occ)[0]
    assert not collides(np.array([[2.0, 0.0]]), occ)[0]  # 2 m to the right: clear (footprint is 1.85 m wide)
    assert collides(np.array([[0.0, 1.5]]), occ)[0]  # the footprint reaches 1.5 m behind the point
    assert not collides(np.array([[0.0, -2.5]]), occ)[0]


def _blocker(step: int, y: float) -> np.ndarray:
    boxes = np.zeros((6, 1, 5))
    valid = np.zeros((6, 1), bool)
    boxes[step, 0] = [0.0, y, 4.0, 2.0, np.pi / 2]
    valid[step, 0] = True
    return occupancy(boxes, valid)


def test_collision_styles_and_gt_exclusion():
    occ = _blocker(step=3, y=20.0)  # a car 20 m ahead at t = 2.0 s (step 4)
    swerve = STRAIGHT + np.stack([np.array([0, 0, 2, 5, 5, 5.0]), np.zeros(6)], -1)
    m = sample_metrics(STRAIGHT, swerve, occ)  # prediction drives into it, GT swerves
    assert m.col_uniad == {1: 0.0, 2: 1.0, 3: 0.0}
    assert m.col_vad[1] == 0.0 and m.col_vad[2] == pytest.approx(0.25) and m.col_vad[3] == pytest.approx(1 / 6)
    same = sample_metrics(STRAIGHT, STRAIGHT, occ)  # GT collides too: excluded, denominators kept
    assert same.col_uniad[2] == 0.0 and same.col_vad[2] == 0.0


def test_accumulator_rows_and_avg():
    acc = MetricAccumulator()
    gt = STRAIGHT
    acc.add(gt, gt, np.zeros((6, GRID, GRID), bool))
    acc.add(gt + [1.0, 0.0], gt, np.zeros((6, GRID, GRID), bool))
    rows = {r["style"]: r for r in acc.rows("model")}
    assert rows["vad"]["l2"]["1s"] == pytest.approx(0.5)
    assert rows["uniad"]["l2"]["avg"] == pytest.approx(0.5)
    assert rows["vad"]["collision"]["avg"] == 0.0 and acc.samples == 2


def test_constant_velocity_baseline():
    can = np.zeros(18)
    can[13:15] = [10.0, 1.0]  # 10 m/s forward, 1 m/s left
    off = constant_velocity_offsets(can)
    assert off.shape == (6, 2) and np.allclose(off, [[-0.5, 5.0]] * 6)
