"""A nuScenes tree read straight from its JSON tables (no nuscenes-devkit needed).

Layout (``<dataroot>/``)::

    v1.0-mini/{scene,sample,sample_data,calibrated_sensor,ego_pose,sensor,log}.json
    samples/CAM_FRONT/<log>__CAM_FRONT__<utime>.jpg     keyframe images
    sweeps/CAM_FRONT/...                                 non-keyframe images (ignored)
    can_bus/<scene>_pose.json                            optional CAN-bus expansion

Only the tables the replay needs are loaded. Rotations are quaternions (w, x, y, z),
translations metres, timestamps microseconds (``utime``), as in the devkit.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from resworld import geometry

TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log")


class NuScenesFormatError(ValueError):
    """The tree lacks a table or a record the replay needs."""


def quaternion_matrix(wxyz: Any) -> np.ndarray:
    """Unit quaternion (w, x, y, z) to a 3x3 rotation matrix (normalised first)."""
    return geometry.quaternion_matrix(wxyz)


def transform(translation: Any, rotation_wxyz: Any) -> np.ndarray:
    """4x4 rigid transform from a nuScenes (translation, rotation) record pair."""
    return geometry.pose_from_record(translation, rotation_wxyz)


class NuScenesTables:
    """The JSON tables of one version, indexed by token."""

    def __init__(self, dataroot: str | Path, version: str = "v1.0-mini"):
        self.dataroot = Path(dataroot)
        self.version = version
        table_dir = self.dataroot / version
        if not table_dir.is_dir():
            raise NuScenesFormatError(f"no table directory {table_dir}")
        self.tables: dict[str, list[dict[str, Any]]] = {}
        for name in TABLES:
            path = table_dir / f"{name}.json"
            if not path.is_file():
                raise NuScenesFormatError(f"missing table {path}")
            with path.open() as f:
                self.tables[name] = json.load(f)
        self._by_token = {name: {r["token"]: r for r in rows} for name, rows in self.tables.items()}
        self._sample_data_of: dict[str, list[dict[str, Any]]] = {}
        for sd in self.tables["sample_data"]:
            self._sample_data_of.setdefault(sd["sample_token"], []).append(sd)

    def get(self, table: str, token: str) -> dict[str, Any]:
        try:
            return self._by_token[table][token]
        except KeyError:
            raise NuScenesFormatError(f"{table} has no record {token!r}") from None

    def scene_names(self) -> list[str]:
        return [s["name"] for s in self.tables["scene"]]

    def scene(self, name: str) -> dict[str, Any]:
        for s in self.tables["scene"]:
            if s["name"] == name:
                return s
        raise NuScenesFormatError(f"no scene {name!r} in {self.version}; scenes: {', '.join(self.scene_names()[:20])}")

    def samples(self, scene: dict[str, Any]) -> list[dict[str, Any]]:
        """The scene's samples (keyframes) in time order, following ``next`` links."""
        out = []
        token = scene["first_sample_token"]
        while token:
            sample = self.get("sample", token)
            out.append(sample)
            token = sample["next"]
            if len(out) > 100_000:
                raise NuScenesFormatError("sample chain does not end")
        return out

    def channel(self, sample_data: dict[str, Any]) -> str:
        calib = self.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
        return self.get("sensor", calib["sensor_token"])["channel"]

    def keyframe_data(self, sample: dict[str, Any]) -> dict[str, dict[str, Any]]:
        """The sample's keyframe sample_data records by channel (CAM_FRONT, LIDAR_TOP, ...)."""
        out = {}
        for sd in self._sample_data_of.get(sample["token"], []):
            if sd.get("is_key_frame", False):
                out[self.channel(sd)] = sd
        return out

    def ego_pose(self, sample_data: dict[str, Any]) -> np.ndarray:
        """Ego-to-global 4x4 at the sample_data's timestamp."""
        pose = self.get("ego_pose", sample_data["ego_pose_token"])
        return transform(pose["translation"], pose["rotation"])

    def ego_pose_record(self, sample_data: dict[str, Any]) -> dict[str, Any]:
        """The raw ``ego_pose`` record (translation, rotation w x y z as logged, timestamp)."""
        return self.get("ego_pose", sample_data["ego_pose_token"])

    def sensor_to_ego(self, sample_data: dict[str, Any]) -> np.ndarray:
        calib = self.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
        return transform(calib["translation"], calib["rotation"])

    def intrinsics(self, sample_data: dict[str, Any]) -> np.ndarray:
        calib = self.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
        k = np.asarray(calib.get("camera_intrinsic") or [], dtype=np.float64)
        if k.shape != (3, 3):
            raise NuScenesFormatError(f"calibrated_sensor {calib['token']} has no 3x3 camera_intrinsic")
        return k


def load_can_bus_pose(can_bus_dir: str | Path, scene_name: str) -> list[dict[str, Any]] | None:
    """``<can_bus_dir>/<scene>_pose.json`` messages sorted by utime, None if absent."""
    path = Path(can_bus_dir) / f"{scene_name}_pose.json"
    if not path.is_file():
        return None
    with path.open() as f:
        messages = json.load(f)
    return sorted(messages, key=lambda m: m["utime"]) or None


def can_bus_ego_status(messages: list[dict[str, Any]] | None, utime: int) -> np.ndarray | None:
    """(9,) accel, rotation rate, velocity (ego axes) for a sample at ``utime``.

    Follows the released converter: the values come from the first pose message
    *after* the sample time (the last message if none is later). None without CAN data.
    """
    if not messages:
        return None
    pick = next((m for m in messages if m["utime"] > utime), messages[-1])
    return np.concatenate([np.asarray(pick[k], dtype=np.float64) for k in ("accel", "rotation_rate", "vel")])
