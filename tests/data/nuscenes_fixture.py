"""A tiny nuScenes-format tree for the replay tests, written from an analytic drive.

Real table layout and file names (``v1.0-mini/*.json``, ``samples/CAM_*/<log>__<channel>__<utime>.jpg``,
``sweeps/...``, ``can_bus/<scene>_pose.json``), one scene of a few samples 0.5 s apart,
nuScenes-like calibration (scene-0061's rig) with intrinsics scaled to small JPEGs, camera
timestamps spread around each sample's LiDAR time, and one non-keyframe sweep per camera
between samples (which the replay must ignore).
"""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

LOG_NAME = "n015-2018-07-24-11-22-45+0800"
SCENE_NAME = "scene-0061"
FULL_W, FULL_H = 1600, 900
T0_US = 1532402927647951

# channel -> (translation, rotation wxyz, intrinsics at 1600x900 or None, time offset to the sample in us)
RIG = {
    "CAM_FRONT_LEFT": ([1.5239, 0.4946, 1.5093], [0.67573, -0.67363, 0.21214, -0.21123], (1272.60, 826.62, 479.75), -30_000),
    "CAM_FRONT": ([1.7008, 0.0159, 1.5110], [0.49980, -0.50303, 0.49978, -0.49737], (1266.42, 816.27, 491.51), -20_000),
    "CAM_FRONT_RIGHT": ([1.5508, -0.4934, 1.4957], [0.20603, -0.20269, 0.68245, -0.67136], (1260.85, 807.97, 495.33), -10_000),
    "CAM_BACK_LEFT": ([1.0357, 0.4848, 1.5910], [0.69242, -0.70316, -0.11648, 0.11203], (1256.74, 792.11, 492.78), 10_000),
    "CAM_BACK": ([0.0283, 0.0035, 1.5791], [0.50379, -0.49740, -0.49419, 0.50455], (809.22, 829.22, 481.78), 20_000),
    "CAM_BACK_RIGHT": ([1.0149, -0.4806, 1.5624], [0.12281, -0.13240, -0.70043, 0.69050], (1259.51, 807.25, 501.20), 30_000),
    "LIDAR_TOP": ([0.9858, 0.0, 1.8402], [0.70675, -0.01530, 0.01740, -0.70708], None, 0),
}
CAMERAS = [c for c in RIG if c.startswith("CAM_")]


@dataclass
class Drive:
    """The analytic ego motion: constant speed and yaw rate from (x0, y0, yaw0)."""

    speed_mps: float = 5.0
    yaw_rate: float = 0.05
    x0: float = 411.3
    y0: float = 1180.9
    yaw0: float = 0.6

    def pose(self, t_s: float) -> np.ndarray:
        yaw = self.yaw0 + self.yaw_rate * t_s
        if abs(self.yaw_rate) < 1e-9:
            x = self.x0 + self.speed_mps * t_s * np.cos(self.yaw0)
            y = self.y0 + self.speed_mps * t_s * np.sin(self.yaw0)
        else:
            r = self.speed_mps / self.yaw_rate
            x = self.x0 + r * (np.sin(yaw) - np.sin(self.yaw0))
            y = self.y0 - r * (np.cos(yaw) - np.cos(self.yaw0))
        out = np.eye(4)
        out[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        out[:3, 3] = [x, y, 0.0]
        return out


@dataclass
class Fixture:
    root: Path
    version: str
    scene: str
    drive: Drive
    sample_utimes: list[int]
    image_wh: tuple[int, int]
    can_bus: list[dict] = field(default_factory=list)


def rotation_from_quaternion(w: float, x: float, y: float, z: float) -> np.ndarray:
    """(w, x, y, z) -> 3x3, written out here so that tests need not lean on resworld.geometry."""
    n = float(np.sqrt(w * w + x * x + y * y + z * z))
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def lidar_lateral(drive: "Drive", t_now: float, t_then: float) -> float:
    """Lateral position (LiDAR x, right) of the LiDAR origin at ``t_then`` in the LiDAR frame at ``t_now``.

    What the released converter thresholds for the command, from the analytic drive.
    """
    lidar_to_ego = np.eye(4)
    lidar_to_ego[:3, :3] = rotation_from_quaternion(*RIG["LIDAR_TOP"][1])
    lidar_to_ego[:3, 3] = RIG["LIDAR_TOP"][0]
    origin_then = drive.pose(t_then) @ lidar_to_ego @ np.array([0.0, 0.0, 0.0, 1.0])
    return float(np.linalg.solve(drive.pose(t_now) @ lidar_to_ego, origin_then)[0])


def _quat_wxyz(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def write_fixture(
    root: str | Path,
    num_samples: int = 8,
    image_wh: tuple[int, int] = (400, 225),
    drive: Drive | None = None,
    version: str = "v1.0-mini",
    with_can_bus: bool = True,
    seed: int = 0,
    negate_ego_rotation: bool = False,
) -> Fixture:
    """Write the tree under ``root``.

    ``negate_ego_rotation`` logs every ego_pose quaternion as -q: the same rotation with
    w < 0, as logs may hold it (the released CAN-bus [3:7] keeps that sign).
    """
    root = Path(root)
    drive = drive or Drive()
    rng = np.random.default_rng(seed)

    def token() -> str:
        return uuid.UUID(bytes=rng.bytes(16), version=4).hex

    w, h = image_wh
    scale = w / FULL_W
    tables: dict[str, list[dict]] = {k: [] for k in ("log", "scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")}
    log_token, scene_token = token(), token()
    tables["log"].append({"token": log_token, "logfile": LOG_NAME, "vehicle": "n015", "date_captured": "2018-07-24", "location": "singapore-onenorth"})

    calib_of = {}
    for channel, (trans, rot, intr, _) in RIG.items():
        sensor_token, calib_token = token(), token()
        tables["sensor"].append({"token": sensor_token, "channel": channel, "modality": "camera" if intr else "lidar"})
        k = [] if intr is None else [[intr[0] * scale, 0.0, intr[1] * scale], [0.0, intr[0] * scale, intr[2] * scale], [0.0, 0.0, 1.0]]
        tables["calibrated_sensor"].append({"token": calib_token, "sensor_token": sensor_token, "translation": trans, "rotation": rot, "camera_intrinsic": k})
        calib_of[channel] = calib_token

    def ego_pose(utime: int) -> str:
        pose = drive.pose((utime - T0_US) / 1e6)
        yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        t = token()
        rotation = [-q for q in _quat_wxyz(yaw)] if negate_ego_rotation else _quat_wxyz(yaw)
        tables["ego_pose"].append({"token": t, "timestamp": utime, "rotation": rotation, "translation": pose[:3, 3].tolist()})
        return t

    def image(path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        yy, xx = np.mgrid[0:h, 0:w]
        base = np.stack([xx * 255 // max(w - 1, 1), yy * 255 // max(h - 1, 1), (xx + yy) % 256], -1)
        noise = rng.integers(0, 12, (h, w, 3))
        Image.fromarray(np.clip(base + noise, 0, 255).astype(np.uint8)).save(path, format="JPEG", quality=90)

    sample_tokens = [token() for _ in range(num_samples)]
    utimes = [T0_US + 500_000 * i for i in range(num_samples)]
    last_sd: dict[str, dict | None] = {c: None for c in RIG}

    def add_sd(channel: str, sample_token: str, utime: int, key: bool) -> None:
        folder = "samples" if key else "sweeps"
        is_cam = channel.startswith("CAM_")
        ext = "jpg" if is_cam else "pcd.bin"
        filename = f"{folder}/{channel}/{LOG_NAME}__{channel}__{utime}.{ext}"
        if is_cam:
            image(root / filename)
        else:
            (root / filename).parent.mkdir(parents=True, exist_ok=True)
            (root / filename).write_bytes(b"")
        rec = {
            "token": token(), "sample_token": sample_token, "ego_pose_token": ego_pose(utime), "calibrated_sensor_token": calib_of[channel],
            "timestamp": utime, "fileformat": "jpg" if is_cam else "pcd", "is_key_frame": key,
            "height": h if is_cam else 0, "width": w if is_cam else 0, "filename": filename, "prev": "", "next": "",
        }
        prev = last_sd[channel]
        if prev is not None:
            prev["next"], rec["prev"] = rec["token"], prev["token"]
        last_sd[channel] = rec
        tables["sample_data"].append(rec)

    for i, (st, ut) in enumerate(zip(sample_tokens, utimes)):
        tables["sample"].append({
            "token": st, "timestamp": ut, "scene_token": scene_token,
            "prev": sample_tokens[i - 1] if i else "", "next": sample_tokens[i + 1] if i + 1 < num_samples else "",
        })
        for channel, (_, _, _, offset) in RIG.items():
            add_sd(channel, st, ut + offset, key=True)
        if i + 1 < num_samples:
            for channel in CAMERAS:  # a sweep between keyframes, tied to the next sample as nuScenes does
                add_sd(channel, sample_tokens[i + 1], ut + 250_000 + RIG[channel][3], key=False)

    tables["scene"].append({
        "token": scene_token, "log_token": log_token, "nbr_samples": num_samples, "first_sample_token": sample_tokens[0],
        "last_sample_token": sample_tokens[-1], "name": SCENE_NAME, "description": "synthetic fixture, gentle left curve",
    })
    (root / version).mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(rows, indent=0))

    can: list[dict] = []
    if with_can_bus:
        for k in range(num_samples * 10 + 10):  # 20 Hz, from 0.25 s before the first sample
            utime = T0_US - 250_000 + 50_000 * k
            t = (utime - T0_US) / 1e6
            pose = drive.pose(t)
            can.append({
                "utime": utime, "pos": pose[:3, 3].tolist(), "orientation": _quat_wxyz(float(np.arctan2(pose[1, 0], pose[0, 0]))),
                "vel": [drive.speed_mps, 0.0, 0.0], "accel": [0.01 * k, 0.0, 9.81], "rotation_rate": [0.0, 0.0, drive.yaw_rate],
            })
        (root / "can_bus").mkdir(parents=True, exist_ok=True)
        (root / "can_bus" / f"{SCENE_NAME}_pose.json").write_text(json.dumps(can))
    return Fixture(root, version, SCENE_NAME, drive, utimes, image_wh, can)
