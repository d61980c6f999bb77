"""Ego-status-only planner inputs: the one feature rule and its training samples, numpy only.

The ego-status baseline follows AD-MLP (Zhai et al., 2023) and "Is Ego Status All You
Need for Open-Loop End-to-End Autonomous Driving?" (Li et al., CVPR 2024): an MLP on
the ego's own state and the driving command, no cameras. Its input is exactly the
ego-status part of what the ResWorld head receives: the CAN-bus matrix (T = 3 frames,
order [t, t-0.5 s, t-1.0 s], 18 values each, ``resworld.geometry.can_bus_matrix``)
and the command. :func:`ego_features` turns that into one vector; training
(``model.ego_mlp``) and numpy inference (``resworld_data.ego_mlp``) both call it, so
the two cannot drift apart.

What the rule keeps (``FEATURE_NAMES`` lists every entry):

* the translation differences of rows 0 and 1 (global axes in the matrix), rotated
  into the *current* ego axes (forward, left) with the current yaw: the last second of
  the ego's path as the current ego sees it, independent of where the world's axes
  point. Row 2's differences are always zero (the oldest row) and are dropped;
* the yaw differences of rows 0 and 1 (degrees in the matrix, wrapped here into
  (-180, 180] whether or not the matrix was built with ``wrap_yaw``), as radians;
* acceleration, rotation rate and velocity (ego axes) of all three rows;
* the command as a one-hot of 3 (``resworld.commands.COMMANDS`` order).

What it drops: the absolute translation, orientation and yaw (``[0:3]`` of the oldest
row, ``[3:7]``, ``[16]``): where the ego stands in the global frame says nothing about
how it should drive, and an MLP would only memorise the training maps. Dropping
``[3:7]`` also makes the rule indifferent to the ``can_bus_rotation`` convention.

Every kept quantity is divided by a fixed scale (``*_SCALE``) chosen from the
synthetic world's ranges (ego speeds up to about 14 m/s, one 0.5 s step up to about
7 m), so that inputs are O(1) without statistics fitted to a data set.

A frame without history is handled as the service and the training data handle it:
the current frame stands in for a missing one (``SynthDataset.history_indices``), and
:func:`ego_samples` builds its matrices by the same rule.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from resworld.commands import COMMANDS
from resworld.geometry import CAN_BUS_DIMS, can_bus_matrix, can_bus_row, command_from_future

from .world.config import KEYFRAME_INTERVAL_S, WorldConfig
from .world.dataset import default_frames_per_scene, scene_split
from .world.scene import Scene

FEATURE_VERSION = 1  # bump when FEATURE_NAMES or a scale changes: old weights then refuse to load
# the weights file shared by the trainer (model.ego_mlp) and the numpy planner (resworld_data.ego_mlp)
WEIGHTS_FORMAT = "resworld-ego-mlp"
WEIGHTS_VERSION = 1  # of the file layout (array names, meta entry)
WEIGHTS_META_KEY = "meta"  # the .npz entry holding the JSON metadata as UTF-8 bytes (uint8)
HISTORY_FRAMES = 3  # rows of the CAN-bus matrix: [t, t-0.5 s, t-1.0 s]

SPEED_SCALE_MPS = 10.0
ACCEL_SCALE_MPS2 = 2.0
ROTATION_RATE_SCALE_RADPS = 0.5
STEP_SCALE_M = 5.0  # one 0.5 s translation difference
YAW_STEP_SCALE_RAD = 0.25  # one 0.5 s yaw difference

# the scene length of the synthetic datasets (40 keyframes, as ``write_dataset`` makes them)
DATASET_DURATION_S = (default_frames_per_scene("keyframe") - 1) * KEYFRAME_INTERVAL_S
DATASET_VAL_FRACTION = 0.2  # ``write_dataset``'s default split

_STATUS_NAMES = ("accel_x", "accel_y", "accel_z", "rot_rate_x", "rot_rate_y", "rot_rate_z", "vel_x", "vel_y", "vel_z")
_STATUS_SCALES = np.repeat([ACCEL_SCALE_MPS2, ROTATION_RATE_SCALE_RADPS, SPEED_SCALE_MPS], 3)

FEATURE_NAMES: tuple[str, ...] = (
    *(f"step{j}_{axis}" for j in range(HISTORY_FRAMES - 1) for axis in ("forward", "left")),
    *(f"yaw_step{j}" for j in range(HISTORY_FRAMES - 1)),
    *(f"row{j}_{name}" for j in range(HISTORY_FRAMES) for name in _STATUS_NAMES),
    *(f"command_{name}" for name in COMMANDS),
)
EGO_FEATURE_DIMS = len(FEATURE_NAMES)


def check_can_bus(can_bus: np.ndarray) -> np.ndarray:
    """``can_bus`` as a finite (3, 18) float64 array, or ValueError naming what is wrong."""
    arr = np.asarray(can_bus, dtype=np.float64)
    if arr.shape != (HISTORY_FRAMES, CAN_BUS_DIMS):
        raise ValueError(f"can_bus must have shape ({HISTORY_FRAMES}, {CAN_BUS_DIMS}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("can_bus has non-finite values")
    return arr


def check_command(command: int) -> int:
    """``command`` as an int index into ``COMMANDS``, or ValueError naming the bad value."""
    if isinstance(command, (bool, np.bool_)) or not isinstance(command, (int, np.integer)):
        raise ValueError(f"command must be an int in 0..{len(COMMANDS) - 1}, got {command!r}")
    if not 0 <= int(command) < len(COMMANDS):
        raise ValueError(f"command must be in 0..{len(COMMANDS) - 1} ({', '.join(COMMANDS)}), got {int(command)}")
    return int(command)


def ego_features(can_bus: np.ndarray, command: int) -> np.ndarray:
    """The baseline's input vector (``EGO_FEATURE_DIMS``,) float32 (layout ``FEATURE_NAMES``).

    Args:
        can_bus: (3, 18) the head's CAN-bus input, rows [t, t-0.5 s, t-1.0 s]
            (``resworld.geometry.can_bus_matrix``).
        command: 0 right, 1 left, 2 straight.
    """
    cb = check_can_bus(can_bus)
    command = check_command(command)
    yaw = cb[0, 16]
    c, s = np.cos(yaw), np.sin(yaw)
    d = cb[: HISTORY_FRAMES - 1, 0:2]  # (2, 2) global xy differences
    steps = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)  # (2, 2) forward, left
    yaw_steps = np.radians((cb[: HISTORY_FRAMES - 1, 17] + 180.0) % 360.0 - 180.0)  # (2,)
    status = cb[:, 7:16] / _STATUS_SCALES  # (3, 9)
    one_hot = np.zeros(len(COMMANDS))
    one_hot[command] = 1.0
    out = np.concatenate([(steps / STEP_SCALE_M).reshape(-1), yaw_steps / YAW_STEP_SCALE_RAD, status.reshape(-1), one_hot])
    return out.astype(np.float32)


@dataclass(frozen=True, eq=False)
class EgoSamples:
    """Keyframe samples of generated scenes, without images. N samples; planning frame, metres.

    ``offsets`` are the logged future as per-step offsets (6, 2) (``Frame.gt_future``),
    0 where ``valid`` is False (past the scene end); ``waypoints`` their cumulative sum,
    the form of the service's ``final_waypoints``. ``scene`` is each sample's index into
    ``scene_ids``.
    """

    features: np.ndarray  # (N, F) float32, ego_features
    can_bus: np.ndarray  # (N, 3, 18) float32, the head's CAN-bus input
    command: np.ndarray  # (N,) int64, from the logged future (Frame.command)
    offsets: np.ndarray  # (N, 6, 2) float64
    valid: np.ndarray  # (N, 6) bool
    scene: np.ndarray  # (N,) int64
    scene_ids: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.features)

    @property
    def waypoints(self) -> np.ndarray:
        """(N, 6, 2) cumulative positions at 0.5 ... 3.0 s (planning frame, m)."""
        return np.cumsum(self.offsets, axis=1)

    @property
    def full_future(self) -> np.ndarray:
        """(N,) bool: all 6 future steps inside the scene (the open-loop metrics' samples)."""
        return self.valid.all(axis=1)


def scene_samples(scene: Scene, num_history: int = HISTORY_FRAMES - 1) -> tuple[np.ndarray, ...]:
    """(can_bus (K, 3, 18), command (K,), offsets (K, 6, 2), valid (K, 6)) for a scene's K keyframes.

    The CAN-bus rows come from ``can_bus_row(ego_to_global, ego_status)`` as in
    ``Scene.frame_at_tick``; history frames are 0.5 s apart and a missing one is the
    current frame (``SynthDataset.history_indices``); the command is the released rule
    on the logged future (``Frame.command``).
    """
    ticks = scene.frame_ticks("keyframe")
    rows = np.stack([can_bus_row(scene.ego_to_global(int(t)), scene.ego_status(int(t))) for t in ticks])
    can_bus, commands, offsets, valid = [], [], [], []
    for i, tick in enumerate(ticks):
        picks = [i] + [i - j if i - j >= 0 else i for j in range(1, num_history + 1)]
        can_bus.append(can_bus_matrix(rows[picks]))
        future, ok = scene.ground_truth(int(tick))[:2]
        commands.append(command_from_future(future))
        offsets.append(future)
        valid.append(ok)
    return np.stack(can_bus), np.array(commands, dtype=np.int64), np.stack(offsets), np.stack(valid)


def dataset_scene_seeds(
    seed: int, num_scenes: int, split: str, val_fraction: float = DATASET_VAL_FRACTION
) -> list[tuple[int, int]]:
    """Scene seeds ``(seed, i)`` of one split of ``write_dataset(num_scenes=..., seed=...)``.

    The split is the dataset's own (``scene_split``: the last scenes are val), so
    samples built from these seeds are those of ``resworld synth --scenes N --seed S``.
    """
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    return [(seed, i) for i, name in enumerate(scene_split(num_scenes, val_fraction)) if name == split]


def ego_samples(
    scenes: Iterable[Scene | int | Sequence[int]],
    duration_s: float = DATASET_DURATION_S,
    world: WorldConfig | None = None,
) -> EgoSamples:
    """Every keyframe of the given scenes as ego-status samples (nothing is rendered).

    Args:
        scenes: generated scenes, or seeds for ``Scene.generate`` (an int or a tuple such
            as ``(dataset_seed, scene_index)``).
        duration_s: scene length for seeds (default: the datasets' 19.5 s, 40 keyframes).
        world: world configuration for seeds (default ``WorldConfig()``).
    """
    parts, ids = [], []
    for k, item in enumerate(scenes):
        scene = item if isinstance(item, Scene) else Scene.generate(item, world, duration_s)
        can_bus, command, offsets, valid = scene_samples(scene)
        feats = np.stack([ego_features(cb, int(c)) for cb, c in zip(can_bus, command)])
        parts.append((feats, can_bus, command, offsets, valid, np.full(len(command), k, dtype=np.int64)))
        ids.append(scene.scene_id)
    if not parts:
        raise ValueError("scenes is empty: ego_samples needs at least one scene")
    cols = [np.concatenate(col) for col in zip(*parts)]
    return EgoSamples(*cols, scene_ids=tuple(ids))
