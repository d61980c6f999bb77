"""nuScenes keyframe inputs, following the released test pipeline (reference section 3).

Per keyframe (sample):

* six cameras (the model's order), each image resized by ``W_net / W_img`` (PIL
  bicubic) and cropped to its bottom ``H_net`` rows; ``post_rot = diag(s, s, 1)``,
  ``post_tran = (0, -top, 0)``; intrinsics are the raw ``camera_intrinsic``;
* ``ego_to_global`` is the ego pose at the first camera's (CAM_FRONT_LEFT) timestamp,
  the released code's key-ego; each camera's ``cam_to_ego`` is
  ``inv(E_key) @ E_cam @ sensor_to_ego`` (its own ego pose at its own timestamp), so
  the service rebuilds the released ``sensor2keyego`` exactly;
* the CAN-bus vector describes the LIDAR_TOP keyframe's ego pose, as logged
  (translation and the quaternion with its sign), as the released dataset builds it;
  ego status (accel, rotation rate, velocity) from ``can_bus/<scene>_pose.json`` if
  present (the first message after the sample time, as the released converter);
* the command follows the released converter: the final GT position (6 samples
  ahead, held at the last sample past the scene end) of the **LiDAR sensor origin**
  in the current LiDAR axes, thresholded at +-2 m (:func:`lidar_command`); a tree
  without a LIDAR_TOP keyframe falls back to the ego-origin rule
  (:func:`resworld.geometry.command_from_future`);
* the ground truth is the next 6 samples' ego positions (ego pose at the sample's
  LIDAR_TOP time) in the current sample's planning frame (x right, y forward, ego
  origin, ``resworld.geometry``), as per-step offsets (zero past the scene end).

numpy (and PIL for the images) only: the offline evaluation (``released_samples``) and
the service replay (``clients.replay``) build their inputs here.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from resworld.geometry import command_from_future, command_from_lateral, ego_xy_to_planning, rigid_inverse

from .tables import NuScenesTables, can_bus_ego_status, load_can_bus_pose

FUTURE_STEPS = 6
SAMPLE_CHANNEL = "LIDAR_TOP"  # whose ego pose is "the sample's" pose (the GT's and the CAN bus's time base)


# --------------------------------------------------------------------------- images


def resize_crop(image: Any, out_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Released test preprocessing: resize by ``W_out / W``, keep the bottom ``H_out`` rows.

    Returns the uint8 RGB (H_out, W_out, 3) image, ``post_rot`` (3, 3) and ``post_tran`` (3,),
    mapping original pixels to network pixels: (u', v') = s (u, v) + (0, -top).
    """
    from PIL import Image

    img = image if isinstance(image, Image.Image) else Image.fromarray(np.asarray(image))
    img = img.convert("RGB")
    out_h, out_w = out_hw
    width, height = img.size
    scale = out_w / width
    resized_h = int(height * scale)
    if resized_h < out_h:
        raise ValueError(f"a {width}x{height} image resized to width {out_w} is {resized_h} rows, fewer than the model's {out_h}")
    top = resized_h - out_h
    resized = img.resize((out_w, resized_h), Image.Resampling.BICUBIC)
    pixels = np.asarray(resized.crop((0, top, out_w, resized_h)), dtype=np.uint8)
    post_rot = np.diag([scale, scale, 1.0])
    post_tran = np.array([0.0, -float(top), 0.0])
    return pixels, post_rot, post_tran


# --------------------------------------------------------------------------- frames


def future_offsets(current_pose: np.ndarray, future_poses: Sequence[np.ndarray], steps: int = FUTURE_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Per-step offsets (steps, 2) of the future ego positions in the current planning frame, and validity."""
    to_ego = rigid_inverse(current_pose)
    positions = np.zeros((steps, 2))
    valid = np.zeros(steps, dtype=bool)
    for k, pose in enumerate(future_poses[:steps]):
        positions[k] = ego_xy_to_planning((to_ego @ pose)[:2, 3])
        valid[k] = True
    prev = np.concatenate([np.zeros((1, 2)), positions[:-1]])
    offsets = np.where(valid[:, None], positions - prev, 0.0)
    return offsets, valid


def lidar_command(current_lidar_to_global: np.ndarray, future_lidar_to_global: Sequence[np.ndarray], steps: int = FUTURE_STEPS, threshold_m: float = 2.0) -> int:
    """The released converter's command: final lateral position of the LiDAR sensor origin.

    ``*_lidar_to_global`` are ``E_lidar @ sensor_to_ego(LIDAR_TOP)`` of the current and
    the following samples. The final position is the ``steps``-th future sample's, or
    the last one's when the scene ends sooner (the converter holds it), in the current
    LiDAR axes (x right); then :func:`resworld.geometry.command_from_lateral`.
    """
    future = list(future_lidar_to_global)[:steps]
    if not future:
        return command_from_lateral(0.0, threshold_m)
    final = rigid_inverse(current_lidar_to_global) @ np.asarray(future[-1], dtype=np.float64)
    return command_from_lateral(float(final[0, 3]), threshold_m)


@dataclass
class KeyframeInputs:
    """One sample's model inputs as the released test pipeline builds them (before history)."""

    index: int
    sample_token: str
    utime: int
    pixels: np.ndarray  # (N, H, W, 3) uint8, resized and cropped
    intrinsics: np.ndarray  # (N, 3, 3) raw camera_intrinsic
    cam_to_ego: np.ndarray  # (N, 4, 4) camera -> key ego (released sensor2keyego of the current frame)
    post_rot: np.ndarray  # (N, 3, 3)
    post_tran: np.ndarray  # (N, 3)
    ego_to_global: np.ndarray  # (4, 4) key ego (CAM_FRONT_LEFT time)
    can_bus_pose: dict[str, list[float]]  # the LIDAR_TOP keyframe's ego_pose record: translation, rotation (w x y z)
    ego_status: np.ndarray | None  # (9,) from the CAN-bus expansion
    command: int
    command_rule: str  # "lidar" (released converter) or "ego" (no LIDAR_TOP keyframe)
    gt_offsets: np.ndarray  # (6, 2) per-step offsets, planning frame, 0 past the scene end
    gt_valid: np.ndarray  # (6,) bool


def keyframe_inputs(
    tables: NuScenesTables,
    scene_name: str,
    cameras: Sequence[str],
    image_hw: tuple[int, int],
    can_bus_dir: str | Path | None = None,
    max_frames: int | None = None,
) -> Iterator[KeyframeInputs]:
    """The scene's samples in time order, built lazily (one sample's images at a time)."""
    from PIL import Image

    scene = tables.scene(scene_name)
    samples = tables.samples(scene)
    can = load_can_bus_pose(can_bus_dir if can_bus_dir is not None else tables.dataroot / "can_bus", scene_name)
    data = [tables.keyframe_data(s) for s in samples]
    for i, sd in enumerate(data):
        missing = [c for c in cameras if c not in sd]
        if missing:
            raise ValueError(f"sample {samples[i]['token']} has no keyframe {missing[0]} image")
    has_lidar = all(SAMPLE_CHANNEL in sd for sd in data)

    def sample_sd(j: int) -> dict[str, Any]:
        return data[j].get(SAMPLE_CHANNEL) or data[j][cameras[0]]

    def lidar_to_global(j: int) -> np.ndarray:
        return tables.ego_pose(data[j][SAMPLE_CHANNEL]) @ tables.sensor_to_ego(data[j][SAMPLE_CHANNEL])

    count = len(samples) if max_frames is None else min(len(samples), max_frames)
    for i in range(count):
        sample, sd = samples[i], data[i]
        key_pose = tables.ego_pose(sd[cameras[0]])
        to_key = rigid_inverse(key_pose)
        per_cam = []
        for name in cameras:
            cam_sd = sd[name]
            with Image.open(tables.dataroot / cam_sd["filename"]) as img:
                pixels, post_rot, post_tran = resize_crop(img, image_hw)
            cam_to_key = to_key @ tables.ego_pose(cam_sd) @ tables.sensor_to_ego(cam_sd)
            per_cam.append((pixels, tables.intrinsics(cam_sd), cam_to_key, post_rot, post_tran))
        pixels, intrinsics, cam_to_key, post_rot, post_tran = (np.stack(x) for x in zip(*per_cam))
        future = range(i + 1, min(i + 1 + FUTURE_STEPS, len(samples)))
        offsets, valid = future_offsets(tables.ego_pose(sample_sd(i)), [tables.ego_pose(sample_sd(j)) for j in future])
        if has_lidar:
            command, rule = lidar_command(lidar_to_global(i), [lidar_to_global(j) for j in future]), "lidar"
        else:
            command, rule = command_from_future(offsets), "ego"
        record = tables.ego_pose_record(sample_sd(i))
        yield KeyframeInputs(
            index=i,
            sample_token=sample["token"],
            utime=int(sample["timestamp"]),
            pixels=pixels,
            intrinsics=intrinsics,
            cam_to_ego=cam_to_key,
            post_rot=post_rot,
            post_tran=post_tran,
            ego_to_global=key_pose,
            can_bus_pose={"translation": [float(v) for v in record["translation"]], "rotation": [float(v) for v in record["rotation"]]},
            ego_status=can_bus_ego_status(can, sample["timestamp"]),
            command=command,
            command_rule=rule,
            gt_offsets=offsets,
            gt_valid=valid,
        )
