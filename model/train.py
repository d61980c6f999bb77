"""Training loop: the released recipe at CPU scale.

AdamW, linear warm-up, gradient clipping, EMA weights (MEGVII schedule), the
paper's objective plus the optional depth loss; deterministic for a seed;
resumable (a stop and resume reproduces the uninterrupted run exactly); logs as
JSONL and CSV, curves as PNG. The shipped checkpoint is the EMA model.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import random
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.checkpoint import save_checkpoint
from model.config import ResWorldConfig
from model.loss import resworld_loss
from model.network import ResWorld

SAMPLE_KEYS = ("images", "intrinsics", "cam_to_ego", "post_rot", "post_tran", "ego_to_global", "can_bus", "command")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (released: AdamW 1e-4, wd 0.01, clip 35, 500-step warm-up).

    Args:
        steps: optimiser steps in all.
        batch_size: samples per step.
        lr: peak learning rate after warm-up; cosine decay to ``lr * final_lr_ratio``.
        warmup_steps, warmup_ratio: linear warm-up from ``lr * warmup_ratio``.
        ema_decay, ema_ramp: EMA decay ``ema_decay * (1 - exp(-updates / ema_ramp))``.
        depth_loss: add the depth BCE (needs depth maps in the samples).
        history_grad: backpropagate through the history frames' stages too (the
            released training encodes them under no_grad).
        seed: seeds torch, numpy and the sample order.
        checkpoint_every: steps between resumable checkpoints.
    """

    steps: int = 2000
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.01
    grad_clip: float = 35.0
    warmup_steps: int = 100
    warmup_ratio: float = 1.0 / 3.0
    final_lr_ratio: float = 0.05
    ema_decay: float = 0.999
    ema_ramp: float = 200.0
    depth_loss: bool = True
    history_grad: bool = False
    seed: int = 0
    checkpoint_every: int = 200
    log_every: int = 10
    threads: int = 0


class EMA:
    """Exponential moving average of weights and float buffers (MEGVII EMA hook).

    ``decay = ema_decay * (1 - exp(-updates / ema_ramp))``; integer buffers
    (``num_batches_tracked``) are copied, not averaged.
    """

    def __init__(self, model: nn.Module, decay: float, ramp: float, updates: int = 0):
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.decay, self.ramp, self.updates = decay, ramp, updates

    def current_decay(self) -> float:
        return self.decay * (1.0 - math.exp(-self.updates / self.ramp))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.current_decay()
        src = model.state_dict()
        for key, value in self.model.state_dict().items():
            if value.dtype.is_floating_point:
                value.mul_(d).add_(src[key].detach(), alpha=1.0 - d)
            else:
                value.copy_(src[key])


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, torch.Tensor]:
    """Stack per-sample numpy dicts into batch tensors."""
    out: dict[str, torch.Tensor] = {}
    optional = [k for k in ("depth", "next_images", "next_ego_to_global", "next_valid") if k in samples[0]]
    for key in list(SAMPLE_KEYS) + ["gt_future", "gt_valid"] + optional:
        arr = np.stack([np.asarray(s[key]) for s in samples])
        if key in ("ego_to_global", "next_ego_to_global"):
            arr = arr.astype(np.float64)
        elif key in ("command",):
            arr = arr.astype(np.int64)
        elif key in ("gt_valid", "next_valid"):
            arr = arr.astype(bool)
        elif arr.dtype != np.uint8:
            arr = arr.astype(np.float32)
        out[key] = torch.from_numpy(np.ascontiguousarray(arr))
    return out


def lr_at(step: int, tc: TrainConfig) -> float:
    if step < tc.warmup_steps:
        return tc.lr * (tc.warmup_ratio + (1 - tc.warmup_ratio) * step / max(1, tc.warmup_steps))
    progress = (step - tc.warmup_steps) / max(1, tc.steps - tc.warmup_steps)
    return tc.lr * (tc.final_lr_ratio + (1 - tc.final_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def sample_order(n: int, steps: int, batch: int, seed: int) -> np.ndarray:
    """The whole run's sample indices (steps, batch): epochs of seeded permutations."""
    rng = np.random.default_rng(seed)
    need = steps * batch
    order = np.concatenate([rng.permutation(n) for _ in range(need // n + 1)])[:need]
    return order.reshape(steps, batch)


def step_loss(model: ResWorld, batch: dict[str, torch.Tensor], use_depth: bool, history_grad: bool = False):
    cfg = model.cfg
    inputs = {k: batch[k] for k in SAMPLE_KEYS}
    bev, depth, frame_to_current = model.encode_frames(
        inputs["images"], inputs["intrinsics"], inputs["cam_to_ego"], inputs["post_rot"], inputs["post_tran"],
        inputs["ego_to_global"], history_grad=history_grad,
    )  # fmt: skip
    warp = frame_to_current if cfg.flags.temporal_mode == "warp" else None
    out = model.head(bev, inputs["can_bus"], inputs["command"], warp)
    depth_maps = batch.get("depth") if use_depth else None
    next_bev = next_valid = None
    if cfg.flags.future_supervision:
        next_bev, next_valid = future_target(model, batch)
    return resworld_loss(
        cfg, out, batch["gt_future"], inputs["command"], batch["gt_valid"],
        depth_probs=depth[:, 0] if depth_maps is not None else None, depth_maps=depth_maps,
        next_bev=next_bev, next_valid=next_valid,
    )  # fmt: skip


@torch.no_grad()
def future_target(model: ResWorld, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """The next frame's BEV embedding in the current ego frame (future supervision ablation).

    The pair [t, t + 0.5 s] goes through the stages like a history: projected into the
    current ego (project mode) or built in its own and warped (warp mode).
    """
    from model.head import warp_bev

    pair = {k: batch[k][:, :1].expand(-1, 2, *batch[k].shape[2:]) for k in ("intrinsics", "cam_to_ego", "post_rot", "post_tran")}
    images = torch.stack([batch["images"][:, 0], batch["next_images"]], 1)
    poses = torch.stack([batch["ego_to_global"][:, 0], batch["next_ego_to_global"]], 1)
    bev, _, frame_to_current = model.encode_frames(
        images, pair["intrinsics"], pair["cam_to_ego"], pair["post_rot"], pair["post_tran"], poses
    )
    target = bev[:, 1]
    if model.cfg.flags.temporal_mode == "warp":
        target = warp_bev(model.cfg, target, frame_to_current[:, 1])
    return target, batch["next_valid"]


@dataclass
class TrainState:
    step: int = 0
    history: list[dict[str, float]] = field(default_factory=list)


class Trainer:
    """Runs (or resumes) one training run into ``out_dir``.

    Files: ``last.pt`` (resumable: weights, EMA, optimiser, step; tensors only),
    ``model.safetensors`` / ``ema.safetensors`` (loadable checkpoints),
    ``log.jsonl``, ``log.csv``, ``curves.png``, ``run.json`` (configs, seeds).
    """

    def __init__(self, cfg: ResWorldConfig, tc: TrainConfig, samples: Sequence[dict[str, Any]], out_dir: str | Path):
        self.cfg, self.tc, self.samples = cfg, tc, samples
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if tc.threads:
            torch.set_num_threads(tc.threads)
        torch.manual_seed(tc.seed)
        np.random.seed(tc.seed)
        random.seed(tc.seed)
        self.model = ResWorld(cfg).train()
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        self.ema = EMA(self.model, tc.ema_decay, tc.ema_ramp)
        self.state = TrainState()
        self.order = sample_order(len(samples), tc.steps, tc.batch_size, tc.seed)
        resume = self.out_dir / "last.pt"
        if resume.is_file():
            self._load(resume)

    def _save(self) -> None:
        blob = {
            "model": self.model.state_dict(),
            "ema": self.ema.model.state_dict(),
            "ema_updates": self.ema.updates,
            "optimizer": self.optimizer.state_dict(),
            "step": self.state.step,
            "torch_rng": torch.get_rng_state(),
        }
        tmp = self.out_dir / "last.pt.tmp"
        torch.save(blob, tmp)
        tmp.replace(self.out_dir / "last.pt")

    def _load(self, path: Path) -> None:
        blob = torch.load(str(path), map_location="cpu", weights_only=True)
        self.model.load_state_dict(blob["model"])
        self.ema.model.load_state_dict(blob["ema"])
        self.ema.updates = int(blob["ema_updates"])
        self.optimizer.load_state_dict(blob["optimizer"])
        self.state.step = int(blob["step"])
        torch.set_rng_state(blob["torch_rng"])
        log = self.out_dir / "log.jsonl"
        if log.is_file():
            rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
            self.state.history = [r for r in rows if r["step"] <= self.state.step]

    def run(self, progress: bool = True, stop_at: int | None = None) -> ResWorld:
        """Train to ``tc.steps`` (or pause at ``stop_at`` with a resumable checkpoint)."""
        tc = self.tc
        end = tc.steps if stop_at is None else min(stop_at, tc.steps)
        (self.out_dir / "run.json").write_text(
            json.dumps({"model_config": self.cfg.to_dict(), "train_config": asdict(tc), "samples": len(self.samples)}, indent=2)
        )
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=tc.steps, initial=self.state.step, desc="train", dynamic_ncols=True)
        start, done = time.time(), 0
        while self.state.step < end:
            step = self.state.step
            lr = lr_at(step, tc)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            batch = collate([self.samples[i] for i in self.order[step]])
            losses = step_loss(self.model, batch, tc.depth_loss, tc.history_grad)
            self.optimizer.zero_grad(set_to_none=True)
            losses.total.backward()
            grad_norm = float(nn.utils.clip_grad_norm_(self.model.parameters(), tc.grad_clip))
            self.optimizer.step()
            self.ema.update(self.model)
            self.state.step += 1
            done += 1
            row = {"step": self.state.step, "lr": lr, "grad_norm": grad_norm}
            row.update({k: float(v.detach()) for k, v in losses._asdict().items()})
            self.state.history.append(row)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{row['total']:.3f}", plan=f"{row['plan']:.3f}", rate=f"{done / (time.time() - start):.2f}it/s")
            if self.state.step % tc.checkpoint_every == 0 or self.state.step == tc.steps:
                self._write_logs()
                self._save()
        if bar is not None:
            bar.close()
        self._write_logs()
        if self.state.step < tc.steps:  # paused
            self._save()
            return self.ema.model
        save_checkpoint(self.model, self.out_dir / "model.safetensors", source="train", step=str(self.state.step))
        save_checkpoint(self.ema.model, self.out_dir / "ema.safetensors", source="train-ema", step=str(self.state.step))
        self._plot()
        return self.ema.model

    def _write_logs(self) -> None:
        rows = self.state.history
        if not rows:
            return
        (self.out_dir / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        with open(self.out_dir / "log.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)

    def _plot(self) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = self.state.history
        steps = [r["step"] for r in rows]
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for key in ("total", "plan", "plan_prior", "depth"):
            axes[0].plot(steps, _smooth([r[key] for r in rows]), label=key)
        axes[0].set_yscale("log")
        axes[0].set_xlabel("step")
        axes[0].set_title("loss (smoothed)")
        axes[0].legend()
        axes[1].plot(steps, [r["lr"] for r in rows])
        axes[1].set_xlabel("step")
        axes[1].set_title("learning rate")
        fig.tight_layout()
        fig.savefig(self.out_dir / "curves.png", dpi=100)
        plt.close(fig)


def _smooth(values: list[float], window: int = 25) -> list[float]:
    out, acc = [], []
    for v in values:
        acc.append(v)
        if len(acc) > window:
            acc.pop(0)
        out.append(sum(acc) / len(acc))
    return out
