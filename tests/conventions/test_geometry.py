"""``resworld.geometry`` against values worked out by hand.

Every expected number below is written out in the test (a 90-degree pose at (3, 4),
a forward-looking camera, the released CAN-bus layout field by field), never
computed with the module under test, so a wrong sign, axis, order or threshold fails
here even where every other producer of model inputs would agree with it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from resworld.commands import COMMANDS
from resworld.geometry import (
    CAN_BUS_DIMS,
    can_bus_matrix,
    can_bus_orientation,
    can_bus_row,
    cameras_to_current,
    check_can_bus_rotation,
    check_rigid,
    command_from_future,
    command_from_lateral,
    ego_xy_to_planning,
    planning_xy_to_ego,
    pose_from_record,
    quaternion_matrix,
    quaternion_wxyz,
    relative_pose,
    rigid_inverse,
    yaw_of,
)

H = math.sqrt(0.5)  # cos 45 deg = sin 45 deg: the quaternion entries of a 90-degree yaw
R5 = math.sqrt(5.0)

# ego -> global of a car at (3, 4) facing global +y (90 degrees left of global +x)
LEFT_AT_3_4 = np.array(
    [
        [0.0, -1.0, 0.0, 3.0],
        [1.0, 0.0, 0.0, 4.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# the same car half a second earlier: at (3, 2) facing global +x
EAST_AT_3_2 = np.array(
    [
        [1.0, 0.0, 0.0, 3.0],
        [0.0, 1.0, 0.0, 2.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# a front camera (OpenCV: x right, y down, z forward) 1.5 m ahead of the ego origin, 1.6 m up:
# its columns are the camera axes in ego axes: x -> -y_ego, y -> -z_ego, z -> +x_ego
FRONT_CAMERA = np.array(
    [
        [0.0, 0.0, 1.0, 1.5],
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 1.6],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _point(t: np.ndarray, xyz: tuple[float, float, float]) -> np.ndarray:
    return (t @ np.array([*xyz, 1.0]))[:3]


# --------------------------------------------------------------------------- frames


def test_ego_to_planning_swaps_axes_and_flips_left_to_right():
    # ego (x forward, y left) -> planning (x right, y forward): (x, y) -> (-y, x)
    ego = np.array([[3.0, 4.0], [5.0, 0.0], [0.0, 2.0], [-1.0, -2.0]])
    want = np.array([[-4.0, 3.0], [0.0, 5.0], [-2.0, 0.0], [2.0, -1.0]])
    np.testing.assert_array_equal(ego_xy_to_planning(ego), want)
    np.testing.assert_array_equal(planning_xy_to_ego(want), ego)
    # any leading shape, e.g. (modes, steps, 2)
    assert ego_xy_to_planning(ego.reshape(2, 2, 2)).shape == (2, 2, 2)
    np.testing.assert_array_equal(ego_xy_to_planning(ego.reshape(2, 2, 2)).reshape(4, 2), want)


def test_rigid_inverse_of_a_left_turned_pose():
    want = np.array(
        [
            [0.0, 1.0, 0.0, -4.0],
            [-1.0, 0.0, 0.0, 3.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    inv = rigid_inverse(LEFT_AT_3_4)
    np.testing.assert_allclose(inv, want, atol=1e-12)
    # the global point 1 m north of the car is 1 m straight ahead of it, (3, 2) is 2 m behind
    np.testing.assert_allclose(_point(inv, (3.0, 5.0, 0.0)), [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(_point(inv, (3.0, 2.0, 0.0)), [-2.0, 0.0, 0.0], atol=1e-12)
    # stacked poses are inverted one by one
    both = rigid_inverse(np.stack([LEFT_AT_3_4, EAST_AT_3_2]))
    np.testing.assert_allclose(both[0], want, atol=1e-12)
    np.testing.assert_allclose(both[1][:3, 3], [-3.0, -2.0, 0.0], atol=1e-12)


def test_rigid_inverse_with_height_and_a_tilt():
    # 90 degrees about x (y -> z) at (1, 2, 3): inverse rotation is z -> y, translation -R^T t = (-1, -3, 2)
    t = np.array(
        [
            [1.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, -1.0, 2.0],
            [0.0, 1.0, 0.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    want = np.array(
        [
            [1.0, 0.0, 0.0, -1.0],
            [0.0, 0.0, 1.0, -3.0],
            [0.0, -1.0, 0.0, 2.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(rigid_inverse(t), want, atol=1e-12)


def test_relative_pose_puts_the_previous_frame_behind_and_turned_right():
    # half a second ago the car stood 2 m behind its current origin, facing what is now its right
    want = np.array(
        [
            [0.0, 1.0, 0.0, -2.0],
            [-1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(relative_pose(LEFT_AT_3_4, EAST_AT_3_2), want, atol=1e-12)
    np.testing.assert_allclose(relative_pose(LEFT_AT_3_4, LEFT_AT_3_4), np.eye(4), atol=1e-12)
    # frames [t, t-1] at once, as the offline plan calls it
    stacked = relative_pose(LEFT_AT_3_4, np.stack([LEFT_AT_3_4, EAST_AT_3_2]))
    np.testing.assert_allclose(stacked, np.stack([np.eye(4), want]), atol=1e-12)


def test_cameras_to_current_moves_the_previous_front_camera():
    # the previous frame's front camera: 1.5 m ahead of the previous origin = current (-2, -1.5),
    # looking east = the current ego's right (-y); the second camera is the ego frame itself
    got = cameras_to_current(LEFT_AT_3_4, EAST_AT_3_2, np.stack([FRONT_CAMERA, np.eye(4)]))
    want_front = np.array(
        [
            [-1.0, 0.0, 0.0, -2.0],
            [0.0, 0.0, -1.0, -1.5],
            [0.0, -1.0, 0.0, 1.6],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    assert got.shape == (2, 4, 4) and got.dtype == np.float64
    np.testing.assert_allclose(got[0], want_front, atol=1e-12)
    np.testing.assert_allclose(got[1][:3, 3], [-2.0, 0.0, 0.0], atol=1e-12)
    # a point 10 m down its optical axis lies 11.5 m to the current ego's right, 2 m back
    np.testing.assert_allclose(_point(got[0], (0.0, 0.0, 10.0)), [-2.0, -11.5, 1.6], atol=1e-12)
    # the current frame's cameras are their own extrinsics
    np.testing.assert_allclose(cameras_to_current(LEFT_AT_3_4, LEFT_AT_3_4, FRONT_CAMERA[None])[0], FRONT_CAMERA, atol=1e-12)


# --------------------------------------------------------------------------- rotations


def test_yaw_is_the_ego_x_heading_in_zero_to_two_pi():
    assert yaw_of(LEFT_AT_3_4) == pytest.approx(math.pi / 2)
    assert yaw_of(EAST_AT_3_2) == pytest.approx(0.0)
    right = np.diag([1.0, 1.0, 1.0, 1.0])
    right[:2, :2] = [[0.0, 1.0], [-1.0, 0.0]]  # facing global -y: 270 degrees, not -90
    assert yaw_of(right) == pytest.approx(3 * math.pi / 2)
    back = np.diag([-1.0, -1.0, 1.0, 1.0])
    assert yaw_of(back) == pytest.approx(math.pi)


@pytest.mark.parametrize(
    "rot, wxyz",
    [
        ([[0, -1, 0], [1, 0, 0], [0, 0, 1]], [H, 0, 0, H]),  # +90 deg about z
        ([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], [H, 0, 0, -H]),  # -90 deg about z
        ([[1, 0, 0], [0, -1, 0], [0, 0, -1]], [0, 1, 0, 0]),  # 180 deg about x
        ([[-1, 0, 0], [0, 1, 0], [0, 0, -1]], [0, 0, 1, 0]),  # 180 deg about y
        ([[-1, 0, 0], [0, -1, 0], [0, 0, 1]], [0, 0, 0, 1]),  # 180 deg about z
        ([[1, 0, 0], [0, 0, -1], [0, 1, 0]], [H, H, 0, 0]),  # +90 deg about x
        ([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], [H, 0, H, 0]),  # +90 deg about y
        ([[0, 0, 1], [1, 0, 0], [0, 1, 0]], [0.5, 0.5, 0.5, 0.5]),  # 120 deg about (1, 1, 1): x -> y -> z
        # 180 deg about the unit axes (2, 1, 0), (0, 2, 1), (1, 0, 2) / sqrt 5: R = 2 n n^T - I, q = (0, n)
        ([[0.6, 0.8, 0], [0.8, -0.6, 0], [0, 0, -1]], [0, 2 / R5, 1 / R5, 0]),
        ([[-1, 0, 0], [0, 0.6, 0.8], [0, 0.8, -0.6]], [0, 0, 2 / R5, 1 / R5]),
        ([[-0.6, 0, 0.8], [0, -1, 0], [0.8, 0, 0.6]], [0, 1 / R5, 0, 2 / R5]),
        # -150 deg about x: (cos 75, -sin 75, 0, 0) with cos 75 = (sqrt 6 - sqrt 2) / 4, sin 75 = (sqrt 6 + sqrt 2) / 4;
        # the large diagonal entry gives x first, w comes out negative and the sign is flipped
        (
            [[1, 0, 0], [0, -math.sqrt(3) / 2, 0.5], [0, -0.5, -math.sqrt(3) / 2]],
            [(math.sqrt(6) - math.sqrt(2)) / 4, -(math.sqrt(6) + math.sqrt(2)) / 4, 0, 0],
        ),
    ],
)
def test_quaternion_of_known_rotations(rot, wxyz):
    rot = np.array(rot, dtype=np.float64)
    np.testing.assert_allclose(quaternion_wxyz(rot), wxyz, atol=1e-12)
    np.testing.assert_allclose(quaternion_matrix(np.array(wxyz, dtype=np.float64)), rot, atol=1e-12)


def test_quaternion_sign_and_scale():
    # q and -q are the same rotation; the matrix -> quaternion direction picks w >= 0
    np.testing.assert_allclose(quaternion_wxyz(LEFT_AT_3_4[:3, :3]), [H, 0, 0, H], atol=1e-12)
    np.testing.assert_allclose(quaternion_matrix(np.array([-H, 0, 0, -H])), LEFT_AT_3_4[:3, :3], atol=1e-12)
    np.testing.assert_allclose(quaternion_matrix(np.array([2.0, 0, 0, 2.0])), LEFT_AT_3_4[:3, :3], atol=1e-12)


def test_pose_from_a_logged_record():
    pose = pose_from_record(np.array([3.0, 4.0, 0.0]), np.array([H, 0.0, 0.0, H]))
    np.testing.assert_allclose(pose, LEFT_AT_3_4, atol=1e-12)


# --------------------------------------------------------------------------- CAN bus

ACCEL = [0.5, -0.25, 9.81]
ROTATION_RATE = [0.01, -0.02, 0.3]
VELOCITY = [4.0, 0.1, 0.0]
EGO_STATUS = np.array(ACCEL + ROTATION_RATE + VELOCITY)


def test_can_bus_row_field_by_field_quaternion():
    pose = LEFT_AT_3_4.copy()
    pose[2, 3] = 0.5
    row = can_bus_row(pose, EGO_STATUS, rotation="quaternion")
    assert row.shape == (CAN_BUS_DIMS,) == (18,)
    np.testing.assert_allclose(row[0:3], [3.0, 4.0, 0.5])  # translation (differenced later)
    np.testing.assert_allclose(row[3:7], [H, 0.0, 0.0, H], atol=1e-12)  # (w, x, y, z)
    np.testing.assert_allclose(row[7:10], ACCEL)
    np.testing.assert_allclose(row[10:13], ROTATION_RATE)
    np.testing.assert_allclose(row[13:16], VELOCITY)
    assert row[16] == pytest.approx(math.pi / 2)  # yaw, radians
    assert row[17] == pytest.approx(90.0)  # the same yaw in degrees (differenced later)


def test_can_bus_row_released_repeats_the_logged_scalar_part():
    # the logged record may hold -q: the released pipeline keeps its sign, four times
    logged = np.array([-H, 0.0, 0.0, -H])
    pose = pose_from_record(np.array([600.5, 1640.25, 0.0]), logged)
    row = can_bus_row(pose, EGO_STATUS, rotation="released", logged_wxyz=logged)
    np.testing.assert_allclose(row[0:3], [600.5, 1640.25, 0.0])
    np.testing.assert_allclose(row[3:7], [-H, -H, -H, -H], atol=1e-12)
    np.testing.assert_allclose(row[7:16], ACCEL + ROTATION_RATE + VELOCITY)
    assert row[16] == pytest.approx(math.pi / 2) and row[17] == pytest.approx(90.0)
    # without the record only the matrix is known: w >= 0
    np.testing.assert_allclose(can_bus_orientation(pose[:3, :3], "released"), [H, H, H, H], atol=1e-12)


def test_can_bus_row_without_status_and_facing_right():
    right = np.eye(4)
    right[:2, :2] = [[0.0, 1.0], [-1.0, 0.0]]
    row = can_bus_row(right)
    np.testing.assert_allclose(row[3:7], [H, 0.0, 0.0, -H], atol=1e-12)
    np.testing.assert_array_equal(row[7:16], np.zeros(9))
    assert row[16] == pytest.approx(3 * math.pi / 2) and row[17] == pytest.approx(270.0)


def test_can_bus_inputs_are_checked():
    with pytest.raises(ValueError, match="9 values"):
        can_bus_row(np.eye(4), np.zeros(6))
    with pytest.raises(ValueError, match="can_bus_rotation"):
        check_can_bus_rotation("wxyz")
    assert check_can_bus_rotation("released") == "released"


def _rows(xy_deg: list[tuple[float, float, float]]) -> np.ndarray:
    """Absolute rows [t, t-1, ...] with translation (x, y, 0), yaw degrees in [17] and a marker elsewhere."""
    rows = np.zeros((len(xy_deg), 18))
    for i, (x, y, deg) in enumerate(xy_deg):
        rows[i, 0:2] = (x, y)
        rows[i, 3:17] = 100.0 + i  # absolute fields: must come through untouched
        rows[i, 17] = deg
    return rows


def test_can_bus_matrix_differences_like_the_released_code():
    # t at 1 deg, t-1 at 359 deg, t-2 at 357 deg: the released code does not wrap
    rows = _rows([(10.0, 20.0, 1.0), (8.0, 19.0, 359.0), (6.5, 18.5, 357.0)])
    got = can_bus_matrix(rows, wrap_yaw=False)
    assert got.dtype == np.float32 and got.shape == (3, 18)
    np.testing.assert_allclose(got[:, 0:3], [[2.0, 1.0, 0.0], [1.5, 0.5, 0.0], [0.0, 0.0, 0.0]])  # global axes
    np.testing.assert_allclose(got[:, 17], [-358.0, 2.0, 0.0])
    np.testing.assert_allclose(got[:, 3:17], rows[:, 3:17])
    # wrapped: the 2-degree left turn reads as +2, not -358
    np.testing.assert_allclose(can_bus_matrix(rows, wrap_yaw=True)[:, 17], [2.0, 2.0, 0.0])


@pytest.mark.parametrize(
    "t_deg, prev_deg, wrapped",
    [
        (10.0, 190.0, 180.0),  # -180 lands on +180: the interval is (-180, 180]
        (190.0, 10.0, 180.0),
        (200.0, 10.0, -170.0),  # 190 deg left is 170 deg right
        (10.0, 189.5, -179.5),
        (359.5, 0.5, -1.0),
        (90.0, 45.0, 45.0),
    ],
)
def test_can_bus_matrix_wraps_yaw_across_plus_minus_180(t_deg, prev_deg, wrapped):
    rows = _rows([(0.0, 0.0, t_deg), (0.0, 0.0, prev_deg)])
    got = can_bus_matrix(rows, wrap_yaw=True)
    assert got[0, 17] == pytest.approx(wrapped) and got[1, 17] == 0.0
    assert can_bus_matrix(rows, wrap_yaw=False)[0, 17] == pytest.approx(t_deg - prev_deg)


# --------------------------------------------------------------------------- command rule


@pytest.mark.parametrize(
    "final_x, command",
    [(1.99, 2), (2.0, 0), (2.01, 0), (-1.99, 2), (-2.0, 1), (-2.01, 1), (0.0, 2), (35.0, 0), (-35.0, 1)],
)
def test_command_from_lateral_at_the_two_metre_threshold(final_x, command):
    assert command_from_lateral(final_x) == command


def test_command_indices_name_the_modes():
    assert [COMMANDS[command_from_lateral(x)] for x in (2.0, -2.0, 0.0)] == ["right", "left", "straight"]
    assert command_from_lateral(1.0, threshold_m=1.0) == 0 and command_from_lateral(0.99, threshold_m=1.0) == 2


def test_command_from_future_uses_the_final_lateral_position():
    # per-step offsets (x right, y forward): it is their sum in x that counts, not the last step
    right = np.array([[1.0, 2.0], [1.0, 2.0], [0.0, 2.0], [0.0, 2.0], [0.0, 2.0], [0.0, 2.0]])
    left = np.array([[-0.5, 1.0]] * 4 + [[0.0, 1.0]] * 2)
    ahead = np.array([[0.0, 30.0]] * 6)  # far forward, no lateral motion
    near = np.array([[0.33, 1.0]] * 6)  # 1.98 m right
    assert command_from_future(right) == 0
    assert command_from_future(left) == 1
    assert command_from_future(ahead) == 2
    assert command_from_future(near) == 2


# --------------------------------------------------------------------------- rigid checks


def test_check_rigid_accepts_poses_and_rounding_noise():
    assert check_rigid(LEFT_AT_3_4) is None
    assert check_rigid(FRONT_CAMERA) is None
    assert check_rigid(LEFT_AT_3_4 + 1e-6) is None  # float32 round trips stay within the tolerance


def test_check_rigid_refuses_what_is_not_a_rigid_transform():
    scaled = LEFT_AT_3_4.copy()
    scaled[:3, :3] *= 2.0
    assert "orthonormal" in check_rigid(scaled)
    slightly_scaled = LEFT_AT_3_4.copy()
    slightly_scaled[:3, :3] *= 1.01
    assert "orthonormal" in check_rigid(slightly_scaled)
    stretched = np.diag([2.0, 0.5, 1.0, 1.0])  # determinant 1, yet not a rotation
    assert "orthonormal" in check_rigid(stretched)
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])  # orthonormal, determinant -1
    assert "determinant" in check_rigid(mirrored)
    projective = LEFT_AT_3_4.copy()
    projective[3] = [0.0, 0.0, 0.1, 1.0]
    assert "last row" in check_rigid(projective)
    broken = LEFT_AT_3_4.copy()
    broken[0, 3] = np.nan
    assert "non-finite" in check_rigid(broken)
    assert "4x4" in check_rigid(LEFT_AT_3_4[:3])
