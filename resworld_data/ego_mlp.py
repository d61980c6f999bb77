"""The ego-status-only MLP baseline: numpy inference of ``weights/ego_mlp.npz`` (closed loop and open loop).

The sanity row of the closed-loop benchmark (AD-MLP, Zhai et al. 2023; "Is Ego Status
All You Need?", Li et al., CVPR 2024): a planner that sees the ego's CAN-bus history
and the command and nothing else. If it scores close to the camera planner, the
scenes reward following the ego's own momentum more than seeing the world
(``docs/driving.md``).

The weights file is written by ``model.ego_mlp.save_npz`` (``resworld train-ego-mlp``):
arrays named by the torch ``state_dict`` keys (``net.0.weight`` (H1, F), ``net.0.bias``,
``net.2.*``, ..., the last layer giving 6 x 2 per-step offsets) and a ``meta`` entry of
UTF-8 JSON bytes. Loading checks every key and shape and the feature layout version,
strictly, as a checkpoint load should; inference is plain float64 numpy, so the same
inputs give the same bits on every call.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from resworld_data.ego_status import (
    EGO_FEATURE_DIMS,
    FEATURE_VERSION,
    WEIGHTS_FORMAT,
    WEIGHTS_META_KEY,
    WEIGHTS_VERSION,
    check_can_bus,
    ego_features,
)

from resworld_data.world.config import FUTURE_STEPS as PLAN_STEPS

DEFAULT_WEIGHTS = Path("weights") / "ego_mlp.npz"  # relative to the repository root


class EgoMLPFormatError(ValueError):
    """A weights file that is not an ego-MLP file this loader can run; the message names the field."""


def default_weights_path() -> Path:
    """The shipped weights, ``weights/ego_mlp.npz`` beside the packages; FileNotFoundError naming
    the path (and the command that makes it) when it is missing."""
    path = Path(__file__).resolve().parent.parent / DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(
            f"ego-MLP weights not found at {path}; train them with `resworld train-ego-mlp --out {DEFAULT_WEIGHTS}`")
    return path


@dataclass(frozen=True, eq=False)
class EgoMLP:
    """A loaded ego-status MLP: ``plan(can_bus, command)`` -> (6, 2) waypoints.

    ``weights[i]`` is layer i's (out, in) matrix and ``biases[i]`` its (out,) bias, float64;
    ReLU between layers, none after the last. ``meta`` is the file's JSON metadata.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    meta: dict[str, Any]
    name: str = "ego_mlp"

    @classmethod
    def load(cls, path: str | Path | None = None) -> "EgoMLP":
        """Read a weights file (default: :func:`default_weights_path`); strict about keys and shapes."""
        path = default_weights_path() if path is None else Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"ego-MLP weights not found at {path}")
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if WEIGHTS_META_KEY not in arrays:
            raise EgoMLPFormatError(f"{path}: no {WEIGHTS_META_KEY!r} entry: not an ego-MLP weights file")
        try:
            meta = json.loads(arrays.pop(WEIGHTS_META_KEY).astype(np.uint8).tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise EgoMLPFormatError(f"{path}: {WEIGHTS_META_KEY!r} is not UTF-8 JSON: {err}") from None
        if not isinstance(meta, dict):
            raise EgoMLPFormatError(f"{path}: {WEIGHTS_META_KEY!r} must be a JSON object")
        expected = {"format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION, "feature_version": FEATURE_VERSION,
                    "in_features": EGO_FEATURE_DIMS, "steps": PLAN_STEPS, "activation": "relu"}
        for key, value in expected.items():
            if meta.get(key) != value:
                raise EgoMLPFormatError(f"{path}: meta[{key!r}] is {meta.get(key)!r}, this planner needs {value!r}")
        hidden = meta.get("hidden")
        if not isinstance(hidden, list) or not hidden or not all(isinstance(h, int) and h > 0 for h in hidden):
            raise EgoMLPFormatError(f"{path}: meta['hidden'] must be a list of positive ints, got {hidden!r}")
        sizes = [EGO_FEATURE_DIMS, *hidden, PLAN_STEPS * 2]
        shapes = {}
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            shapes[f"net.{2 * i}.weight"] = (n_out, n_in)
            shapes[f"net.{2 * i}.bias"] = (n_out,)
        missing = sorted(set(shapes) - set(arrays))
        unexpected = sorted(set(arrays) - set(shapes))
        misshaped = [f"{k} {arrays[k].shape} != {shapes[k]}" for k in sorted(set(shapes) & set(arrays))
                     if arrays[k].shape != shapes[k]]
        if missing or unexpected or misshaped:
            raise EgoMLPFormatError(
                f"{path}: missing {missing}, unexpected {unexpected}, mis-shaped {misshaped}")
        for key in shapes:
            if not np.all(np.isfinite(arrays[key])):
                raise EgoMLPFormatError(f"{path}: {key} has non-finite values")
        params = {}
        for key in shapes:
            a = arrays[key].astype(np.float64)
            a.setflags(write=False)  # one loaded model is shared read-only by every planner
            params[key] = a
        layers = range(len(sizes) - 1)
        return cls(tuple(params[f"net.{2 * i}.weight"] for i in layers), tuple(params[f"net.{2 * i}.bias"] for i in layers), meta)

    def offsets(self, can_bus: np.ndarray, command: int) -> np.ndarray:
        """(6, 2) float64 per-step offsets (the network's output) for one CAN-bus matrix."""
        x = ego_features(check_can_bus(can_bus), command).astype(np.float64)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = w @ x + b
            if i < len(self.weights) - 1:
                x = np.maximum(x, 0.0)
        return x.reshape(PLAN_STEPS, 2)

    def plan(self, can_bus: np.ndarray, command: int) -> np.ndarray:
        """(6, 2) float64 waypoints at 0.5 ... 3.0 s, planning frame of the ego now (x right, y forward, m).

        Args:
            can_bus: (3, 18) the head's CAN-bus input, rows [t, t-0.5 s, t-1.0 s], built by
                ``resworld.geometry.can_bus_matrix`` from ``can_bus_row`` of each frame (the
                current frame standing in for missing history, as the service does).
            command: 0 right, 1 left, 2 straight (``resworld.commands.COMMANDS``).
        """
        return np.cumsum(self.offsets(can_bus, command), axis=0)
