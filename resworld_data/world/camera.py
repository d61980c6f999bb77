"""The 6-camera rig: extrinsics (camera -> ego) and intrinsics at the rendered size.

Camera frame = OpenCV: x right, y down, z forward (optical axis); pixel (row v, col u)
has its centre at integer coordinates, so a point projects to
``u = fx * x / z + cx``, ``v = fy * y / z + cy`` and lands in pixel ``(round(v), round(u))``.

Intrinsics start from a nominal nuScenes-sized 1600 x 900 image with principal point
at its centre and ``fx = fy = 800 / tan(hfov / 2)``; they are then scaled by
``width / 1600`` and the bottom ``height`` rows are kept, which is what the released
test pipeline's resize (0.44) and crop (top 140 rows) do to a nuScenes image. For
256 x 704 this gives exactly the official input geometry, for 96 x 256 the same view at
a smaller scale. The rendered image is the network input, so post_rot = I, post_tran = 0.
"""

from __future__ import annotations

import numpy as np

from .config import NUSCENES_RIG, CameraSpec

NOMINAL_WIDTH = 1600
NOMINAL_HEIGHT = 900


def nominal_intrinsics(hfov_deg: float) -> np.ndarray:
    """3x3 intrinsics of the nominal 1600 x 900 image for a horizontal FOV."""
    f = (NOMINAL_WIDTH / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, NOMINAL_WIDTH / 2], [0.0, f, NOMINAL_HEIGHT / 2], [0.0, 0.0, 1.0]])


def scale_intrinsics(k: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize a 1600 x 900 camera to ``width`` and keep the bottom ``height`` rows."""
    scale = width / NOMINAL_WIDTH
    crop_top = NOMINAL_HEIGHT * scale - height  # negative: rows added above (more sky)
    out = np.array(k, dtype=np.float64)
    out[:2] *= scale
    out[1, 2] -= crop_top
    return out


def cam_to_ego_matrix(spec: CameraSpec) -> np.ndarray:
    """4x4 camera -> ego transform of a camera (float64)."""
    yaw, pitch = np.radians(spec.yaw_deg), np.radians(spec.pitch_deg)
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    out = np.eye(4)
    out[:3, :3] = np.stack([right, down, forward], axis=1)  # columns = camera axes in ego
    out[:3, 3] = spec.translation_m
    return out


class CameraRig:
    """Calibration of a camera rig at one image size.

    Args:
        height, width: rendered (= network input) image size in pixels.
        cameras: camera specs in the model's camera order.
    """

    def __init__(self, height: int, width: int, cameras: tuple[CameraSpec, ...] = NUSCENES_RIG) -> None:
        self.height, self.width = int(height), int(width)
        self.cameras = tuple(cameras)
        self.names = tuple(c.name for c in self.cameras)
        self.cam_to_ego = np.stack([cam_to_ego_matrix(c) for c in self.cameras])  # (N, 4, 4) float64
        self.intrinsics64 = np.stack(
            [scale_intrinsics(nominal_intrinsics(c.hfov_deg), self.height, self.width) for c in self.cameras])
        self.intrinsics = self.intrinsics64.astype(np.float32)  # (N, 3, 3)
        n = len(self.cameras)
        self.post_rot = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))  # (N, 3, 3)
        self.post_tran = np.zeros((n, 3), dtype=np.float32)  # (N, 3)

    def __len__(self) -> int:
        return len(self.cameras)

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project ego-frame points (P, 3) into every camera.

        Returns pixel coordinates (N, P, 2) as (u, v) and depth along each camera's z (N, P).
        """
        pts = np.asarray(points_ego, dtype=np.float64)
        rot = self.cam_to_ego[:, :3, :3]
        cam = np.einsum("nji,npj->npi", rot, pts[None] - self.cam_to_ego[:, None, :3, 3])  # R^T (p - t)
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.einsum("nij,npj->npi", self.intrinsics64, cam)[..., :2] / z[..., None]
        return uv, z
