"""The ego-status-only MLP baseline (``ego_mlp``): network, training, weights file.

AD-MLP (Zhai et al., 2023) and "Is Ego Status All You Need for Open-Loop End-to-End
Autonomous Driving?" (Li et al., CVPR 2024) show that an MLP on the ego status and the
driving command, no cameras, matches camera planners in open-loop nuScenes L2. This
module trains that baseline on the synthetic world so that the closed-loop benchmark
can carry it as a sanity row (``docs/driving.md``).

* Input: ``resworld_data.ego_status.ego_features`` of the head's CAN-bus matrix and
  the command (the one feature rule, shared with the numpy planner).
* Network: ``Linear -> ReLU`` twice, then a ``Linear`` to 6 x 2 per-step offsets in
  the planning frame (x right, y forward, metres), the head's output form; the plan is
  their cumulative sum (waypoints at 0.5 ... 3.0 s, as ``final_waypoints``).
* Loss: the planner's L1 (``model.loss.planning_l1``, the released mmdet reduction)
  on the valid steps of the logged future: the camera planner's objective, without
  the cameras.
* Weights: a ``.npz`` whose array names are the ``state_dict`` keys and whose
  ``meta`` entry is a UTF-8 JSON object (feature layout version, hidden sizes,
  training seeds, validation L2). ``resworld_data.ego_mlp.EgoMLP`` runs it with
  numpy alone.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.loss import planning_l1
from model.metrics import HORIZONS, constant_velocity_offsets, cumulative
from resworld_data.ego_status import (
    EGO_FEATURE_DIMS,
    FEATURE_NAMES,
    FEATURE_VERSION,
    WEIGHTS_FORMAT,
    WEIGHTS_META_KEY,
    WEIGHTS_VERSION,
    EgoSamples,
)
from resworld_data.world.config import FUTURE_STEPS
from resworld_data.world.dataset import save_npz as save_arrays


@dataclass(frozen=True)
class EgoMLPConfig:
    """Shape of the network. ``hidden``: units of each hidden layer (2 layers, AD-MLP style)."""

    in_features: int = EGO_FEATURE_DIMS
    hidden: tuple[int, ...] = (64, 64)
    steps: int = FUTURE_STEPS  # waypoints, 0.5 s apart

    def __post_init__(self) -> None:
        if self.in_features < 1 or self.steps < 1 or not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"EgoMLPConfig needs positive sizes, got {self}")


class EgoMLP(nn.Module):
    """features (B, F) -> per-step offsets (B, steps, 2), planning frame, metres."""

    def __init__(self, cfg: EgoMLPConfig = EgoMLPConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        sizes = (cfg.in_features, *cfg.hidden)
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(sizes[-1], cfg.steps * 2))
        self.net = nn.Sequential(*layers)  # keys net.0, net.2, ..., the last Linear at net.{2 * len(hidden)}

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features).reshape(-1, self.cfg.steps, 2)  # (B, steps, 2)

    def waypoints(self, features: torch.Tensor) -> torch.Tensor:
        """(B, steps, 2) cumulative positions (the plan)."""
        return torch.cumsum(self(features), dim=1)


@dataclass(frozen=True)
class TrainConfig:
    """Recipe. AdamW with a linear warm-up and cosine decay to 5 % (the camera planner's
    schedule shape, ``docs/training.md``); ``seed`` fixes the initialisation and the
    sample order."""

    steps: int = 3000
    batch_size: int = 256
    lr: float = 3e-3  # of 1e-3 and 3e-3 (3000 steps, batch 256), the lower val L2
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError(f"TrainConfig needs lr > 0, weight_decay >= 0, warmup_steps >= 0, got {self}")


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """lr at ``step`` (0-based): warm-up from lr/3, then cosine from lr to 5 % of it."""
    if step < cfg.warmup_steps:
        return cfg.lr * (1 / 3 + (2 / 3) * step / cfg.warmup_steps)
    span = max(cfg.steps - cfg.warmup_steps, 1)
    progress = min((step - cfg.warmup_steps) / span, 1.0)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))


def _tensors(samples: EgoSamples) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (torch.from_numpy(np.ascontiguousarray(samples.features, dtype=np.float32)),
            torch.from_numpy(samples.offsets.astype(np.float32)),
            torch.from_numpy(samples.valid))


def plan_loss(model: EgoMLP, features: torch.Tensor, offsets: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The planner's L1 on valid steps; the MLP has one mode, always the commanded one."""
    pred = model(features)[:, None]  # (B, 1, steps, 2)
    return planning_l1(pred, offsets, torch.zeros(len(pred), dtype=torch.long), valid)


def train_ego_mlp(
    samples: EgoSamples,
    train: TrainConfig = TrainConfig(),
    cfg: EgoMLPConfig = EgoMLPConfig(),
    log: Callable[[int, float], None] | None = None,
    log_every: int = 100,
) -> tuple[EgoMLP, list[float]]:
    """Train on ``samples``; returns the model (eval mode) and the loss of every step.

    Deterministic given ``train.seed`` (one torch generator drives the initialisation
    and the batches; batches are drawn without replacement, reshuffled every epoch).
    """
    if len(samples) == 0:
        raise ValueError("samples is empty: nothing to train on")
    if samples.features.shape[1] != cfg.in_features:
        raise ValueError(f"samples have {samples.features.shape[1]} features, the config expects {cfg.in_features}")
    gen = torch.Generator().manual_seed(train.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=gen)))
        model = EgoMLP(cfg)
    feats, offsets, valid = _tensors(samples)
    opt = torch.optim.AdamW(model.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    batch = min(train.batch_size, len(feats))
    order, at = torch.randperm(len(feats), generator=gen), 0
    losses: list[float] = []
    model.train()
    for step in range(train.steps):
        if at + batch > len(order):
            order, at = torch.randperm(len(feats), generator=gen), 0
        idx = order[at : at + batch]
        at += batch
        for group in opt.param_groups:
            group["lr"] = learning_rate(train, step)
        loss = plan_loss(model, feats[idx], offsets[idx], valid[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if log is not None and ((step + 1) % log_every == 0 or step + 1 == train.steps):
            log(step + 1, losses[-1])
    model.eval()
    return model, losses


def predict(model: EgoMLP, features: np.ndarray) -> np.ndarray:
    """(N, steps, 2) float64 cumulative waypoints for (N, F) features."""
    with torch.no_grad():
        return model.waypoints(torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))).double().numpy()


def l2_table(pred: np.ndarray, gt: np.ndarray) -> dict[str, dict[str, float]]:
    """Open-loop L2 of cumulative waypoints (N, 6, 2) against GT, both styles (``model.metrics``).

    VAD style: mean distance over the steps up to each horizon; UniAD style: the
    distance at the horizon; "avg" is the mean over 1, 2 and 3 s.
    """
    dist = np.linalg.norm(np.asarray(pred, dtype=np.float64) - gt, axis=-1)  # (N, 6)
    if len(dist) == 0:
        raise ValueError("no samples to score")
    out: dict[str, dict[str, float]] = {}
    for style in ("vad", "uniad"):
        row = {f"{h}s": float((dist[:, : 2 * h].mean(1) if style == "vad" else dist[:, 2 * h - 1]).mean()) for h in HORIZONS}
        row["avg"] = float(np.mean(list(row.values())))
        out[style] = row
    return out


def constant_velocity_waypoints(can_bus: np.ndarray) -> np.ndarray:
    """(N, 6, 2) the current CAN-bus velocity held for 3 s (``resworld eval``'s baseline)."""
    return np.stack([cumulative(constant_velocity_offsets(cb[0])) for cb in np.asarray(can_bus)])


def open_loop_rows(model: EgoMLP, samples: EgoSamples) -> dict[str, dict[str, dict[str, float]]]:
    """L2 tables of the MLP, constant velocity and stationary on the samples with a full future."""
    keep = samples.full_future
    gt = samples.waypoints[keep]
    return {
        "ego_mlp": l2_table(predict(model, samples.features[keep]), gt),
        "constant_velocity": l2_table(constant_velocity_waypoints(samples.can_bus[keep]), gt),
        "stationary": l2_table(np.zeros_like(gt), gt),
    }


def layout_meta(cfg: EgoMLPConfig) -> dict[str, Any]:
    """What a weights file must say about its layout for a loader to run it."""
    return {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "feature_version": FEATURE_VERSION,
        "feature_names": list(FEATURE_NAMES),
        "in_features": cfg.in_features,
        "hidden": list(cfg.hidden),
        "steps": cfg.steps,
        "activation": "relu",
        "output": "per-step offsets (steps, 2), planning frame (x right, y forward), m; the plan is their cumsum",
    }


def save_npz(model: EgoMLP, path: str | Path, meta: dict[str, Any]) -> Path:
    """Write the weights (float32, ``state_dict`` names) and ``meta`` as JSON into one ``.npz``.

    The layout keys (format, feature version, sizes) are always those of ``model``:
    ``meta`` adds to them (training seeds, validation L2, ...) and may not contradict
    them. The file's bytes depend on the contents only (fixed zip timestamps).
    """
    layout = layout_meta(model.cfg)
    for key, value in layout.items():
        if key in meta and meta[key] != value:
            raise ValueError(f"meta[{key!r}] = {meta[key]!r} contradicts the model ({value!r})")
    try:
        text = json.dumps({**meta, **layout}, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"meta must be JSON-able (finite numbers, str keys): {err}") from None
    arrays = {name: t.detach().cpu().numpy().astype(np.float32) for name, t in model.state_dict().items()}
    arrays[WEIGHTS_META_KEY] = np.frombuffer(text.encode(), dtype=np.uint8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_arrays(path, arrays)
    return path
