"""Frame conventions and per-frame input assembly, numpy only.

Shared by the model's offline path, the service, the synthetic world and the
clients, so that every producer of model inputs builds them the same way.

Frames (``docs/conventions.md``):

* **ego**: x forward, y left, z up, metres. Poses are ego-to-global 4x4 matrices.
* **planning**: x right, y forward (nuScenes LIDAR_TOP axes) with the ego origin;
  trajectories are per-step offsets in this frame, metres.

The CAN-bus/ego vector follows the released code's 18-entry layout:
``[0:3]`` translation difference to the previous frame (global axes, m),
``[3:7]`` orientation (see below), ``[7:10]`` acceleration (m/s^2),
``[10:13]`` rotation rate (rad/s), ``[13:16]`` velocity (m/s), ``[16]`` yaw (rad,
[0, 2pi)), ``[17]`` yaw difference to the previous frame (degrees).

The orientation entries ``[3:7]`` follow one of two conventions, a property of the
model (its config's ``can_bus_rotation``, carried in the export manifest):

* ``"released"``: ``[w, w, w, w]``, the quaternion's scalar part four times, with the
  sign of the logged quaternion. The released dataset assigns a pyquaternion object to
  the slice and numpy converts it through ``Quaternion.__float__`` (which returns w),
  so this is what the released checkpoint was trained on.
* ``"quaternion"``: the unit quaternion (w, x, y, z) with w >= 0 (the models trained here).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

CAN_BUS_DIMS = 18
EGO_STATUS_DIMS = 9  # acceleration (3), rotation rate (3), velocity (3)

CanBusRotation = Literal["released", "quaternion"]
CAN_BUS_ROTATIONS: tuple[str, ...] = ("released", "quaternion")
# a model whose config predates the field was trained on the true quaternion
LEGACY_CAN_BUS_ROTATION = "quaternion"

# planning frame <- ego frame: x_plan = -y_ego, y_plan = x_ego
EGO_TO_PLANNING_2D = np.array([[0.0, -1.0], [1.0, 0.0]])


def ego_xy_to_planning(xy: np.ndarray) -> np.ndarray:
    """Ego-frame (x forward, y left) points (..., 2) to planning-frame points."""
    return np.asarray(xy, dtype=np.float64) @ EGO_TO_PLANNING_2D.T


def planning_xy_to_ego(xy: np.ndarray) -> np.ndarray:
    """Planning-frame (x right, y forward) points (..., 2) to ego-frame points."""
    return np.asarray(xy, dtype=np.float64) @ EGO_TO_PLANNING_2D


def rigid_inverse(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms (..., 4, 4), exact for rotations."""
    t = np.asarray(t, dtype=np.float64)
    out = np.zeros_like(t)
    rot = t[..., :3, :3]
    out[..., :3, :3] = np.swapaxes(rot, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", rot, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_pose(current_ego_to_global: np.ndarray, frame_ego_to_global: np.ndarray) -> np.ndarray:
    """Transform from a frame's ego into the current ego: inv(E_cur) @ E_f (float64)."""
    return rigid_inverse(current_ego_to_global) @ np.asarray(frame_ego_to_global, dtype=np.float64)


def cameras_to_current(
    current_ego_to_global: np.ndarray, frame_ego_to_global: np.ndarray, cam_to_ego: np.ndarray
) -> np.ndarray:
    """Camera -> current ego for every camera of a frame, (N, 4, 4) float64.

    The released code's ``sensor2keyego = K^-1 . ego2global . sensor2ego``.
    """
    rel = relative_pose(current_ego_to_global, frame_ego_to_global)
    return rel[None] @ np.asarray(cam_to_ego, dtype=np.float64)


def yaw_of(ego_to_global: np.ndarray) -> np.ndarray:
    """Heading of the ego x-axis in the global frame, radians in [0, 2pi)."""
    t = np.asarray(ego_to_global, dtype=np.float64)
    return np.mod(np.arctan2(t[..., 1, 0], t[..., 0, 0]), 2 * np.pi)


def quaternion_wxyz(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) to a unit quaternion (w, x, y, z) with w >= 0."""
    m = np.asarray(rot, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quaternion_matrix(wxyz: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z), normalised first, to a 3x3 rotation matrix."""
    q = np.asarray(wxyz, dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_from_record(translation: np.ndarray, rotation_wxyz: np.ndarray) -> np.ndarray:
    """4x4 rigid transform from a logged (translation, rotation quaternion w x y z) pair."""
    t = np.eye(4)
    t[:3, :3] = quaternion_matrix(rotation_wxyz)
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def check_can_bus_rotation(rotation: str) -> str:
    if rotation not in CAN_BUS_ROTATIONS:
        raise ValueError(f"can_bus_rotation must be one of {list(CAN_BUS_ROTATIONS)}, got {rotation!r}")
    return rotation


def can_bus_orientation(rot: np.ndarray, rotation: str = "quaternion", logged_wxyz: np.ndarray | None = None) -> np.ndarray:
    """The four orientation entries ``[3:7]`` of the CAN-bus vector for the rotation ``rot`` (3, 3).

    ``logged_wxyz`` is the quaternion as logged (a nuScenes ``ego_pose`` record): under
    ``"released"`` its scalar part, sign included, is what the released pipeline
    repeats. Without it the sign is that of ``quaternion_wxyz`` (w >= 0): a matrix does
    not carry the sign of the quaternion it was made from.
    """
    check_can_bus_rotation(rotation)
    q = quaternion_wxyz(rot)
    if rotation == "quaternion":
        return q
    w = float(q[0]) if logged_wxyz is None else float(np.asarray(logged_wxyz, dtype=np.float64)[0])
    return np.full(4, w)


def can_bus_row(
    ego_to_global: np.ndarray,
    ego_status: np.ndarray | None = None,
    rotation: str = "quaternion",
    logged_wxyz: np.ndarray | None = None,
) -> np.ndarray:
    """The absolute part of one frame's 18-vector (differences still zero).

    Args:
        ego_to_global: the ego pose the vector describes (released: the LiDAR keyframe's).
        ego_status: (9,) acceleration, rotation rate, velocity; zeros when None.
        rotation: the ``[3:7]`` convention, ``"released"`` or ``"quaternion"`` (module docstring).
        logged_wxyz: the pose's rotation as logged, for the sign under ``"released"``.
    """
    pose = np.asarray(ego_to_global, dtype=np.float64)
    row = np.zeros(CAN_BUS_DIMS, dtype=np.float64)
    row[0:3] = pose[:3, 3]
    row[3:7] = can_bus_orientation(pose[:3, :3], rotation, logged_wxyz)
    if ego_status is not None:
        status = np.asarray(ego_status, dtype=np.float64)
        if status.shape != (EGO_STATUS_DIMS,):
            raise ValueError(f"ego_status must have {EGO_STATUS_DIMS} values, got shape {status.shape}")
        row[7:16] = status
    yaw = float(yaw_of(pose))
    row[16] = yaw
    row[17] = np.degrees(yaw)
    return row


def can_bus_matrix(rows: np.ndarray, wrap_yaw: bool = True) -> np.ndarray:
    """Stack absolute rows (T, 18), order [t, t-1, ..., t-k], into the model's input.

    Rows 0..T-2 get translation and yaw differences to the next-older row; the oldest
    row's differences are zero (released behaviour). ``wrap_yaw`` wraps the degree
    difference into (-180, 180]; the released code does not wrap.
    """
    rows = np.asarray(rows, dtype=np.float64)
    out = rows.copy()
    out[:-1, 0:3] = rows[:-1, 0:3] - rows[1:, 0:3]
    diff = rows[:-1, 17] - rows[1:, 17]
    if wrap_yaw:
        diff = (diff + 180.0) % 360.0 - 180.0
        diff[diff == -180.0] = 180.0
    out[:-1, 17] = diff
    out[-1, 0:3] = 0.0
    out[-1, 17] = 0.0
    return out.astype(np.float32)


def command_from_lateral(final_x_m: float, threshold_m: float = 2.0) -> int:
    """Released rule on the final lateral position (x right, metres): x >= 2 m -> 0 (right),
    x <= -2 m -> 1 (left), else 2 (straight)."""
    if final_x_m >= threshold_m:
        return 0
    if final_x_m <= -threshold_m:
        return 1
    return 2


def command_from_future(future_offsets: np.ndarray, threshold_m: float = 2.0) -> int:
    """Driving command from the GT future (per-step offsets, planning frame, ego origin).

    The rule for data without a LiDAR calibration (the synthetic world): the released
    thresholds applied to the ego origin's final lateral position. Logged nuScenes data
    uses the LiDAR origin (``clients.replay.nuscenes.lidar_command``).
    """
    return command_from_lateral(float(np.sum(np.asarray(future_offsets)[:, 0])), threshold_m)


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)


def check_rigid(t: np.ndarray, tol: float = 1e-3) -> str | None:
    """None if ``t`` is a finite rigid 4x4 transform, else what is wrong with it."""
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (4, 4):
        return f"must be 4x4, got shape {tuple(t.shape)}"
    if not np.all(np.isfinite(t)):
        return "has non-finite values"
    # max |difference| rather than np.allclose: the same test without allclose's per-call
    # overhead, which dominates on a 4x4 (this runs per camera per frame)
    if np.abs(t[3] - _LAST_ROW).max() > tol:
        return "last row must be [0, 0, 0, 1]"
    rot = t[:3, :3]
    if np.abs(rot @ rot.T - _EYE3).max() > tol or abs(np.linalg.det(rot) - 1.0) > tol:
        return "rotation part is not orthonormal with determinant 1"
    return None
