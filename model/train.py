"""Training loop: the released recipe at CPU scale.

AdamW, linear warm-up, gradient clipping, EMA weights (MEGVII schedule), the
paper's objective plus the optional depth loss; deterministic for a seed;
resumable (a run directory holding ``last.pt`` continues where it stopped, and a
stop and resume reproduces the uninterrupted run exactly; a directory holding a
different run is refused). Logs: one progress line every ``log_every`` steps
(steps/s, samples/s, elapsed, ETA), per-step loss terms (JSONL, CSV), validation
metrics of the EMA model every ``eval_every`` steps (JSONL, CSV), curves as PNG,
and the run's compute in ``summary.json``. The shipped checkpoint is the EMA model.

On ``device="cuda"`` the model, its optimiser state, the EMA and each batch live on
the GPU while the samples are assembled on the CPU, one batch ahead, in pinned
memory; the arithmetic stays float32 (TF32 off), and every file holds CPU tensors,
so a run's files look the same whichever device wrote them. CUDA runs are seeded
but not bit for bit reproducible (grid sampling's backward, ``grid_sample``, adds with
atomics); on the CPU nothing changes.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import platform
import random
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.checkpoint import read_checkpoint, save_checkpoint, state_dict_sha256
from model.config import ResWorldConfig
from model.loss import resworld_loss
from model.network import ResWorld
from resworld_runtime.offline import INPUT_KEYS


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
        log_every: steps between progress lines.
        eval_every: steps between validation evaluations of the EMA model (0: only
            after the last step; none without validation samples).
        eval_samples: validation samples per evaluation, evenly spaced over the
            split (0: all of them).
        threads: torch intra-op threads (0: torch's default).
        init: a checkpoint of ours (safetensors) whose weights start the run instead of
            a fresh initialisation (a warm start: fine-tuning on another world); its
            model config must equal the run's, loss weights apart. The run's identity
            holds the weights' hash, not the path, so moving the file keeps a run resumable.
        channels_last: keep the convolution weights (and so their activations) in
            channels-last memory layout, in which oneDNN's CPU kernels run a training
            step faster (docs/training.md). The same arithmetic up to float rounding, but
            dropout draws its masks in memory order, so a run is tied to its layout
            (runs stored before the option existed used the default layout).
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
    eval_every: int = 0
    eval_samples: int = 128
    threads: int = 0
    channels_last: bool = True
    init: str = ""


# settings that change how a run is watched, not what it computes: a run may resume with others
OPERATIONAL_FIELDS = ("checkpoint_every", "log_every", "eval_every", "eval_samples", "threads")
# recipe fields added after runs were stored, with the value those runs used
STORED_BEFORE = {"channels_last": False, "init": ""}
# every file a run writes into its directory (``fresh`` removes exactly these)
RUN_FILES = (
    "last.pt", "last.pt.tmp", "model.safetensors", "ema.safetensors", "log.jsonl", "log.csv",
    "eval_log.jsonl", "eval_log.csv", "curves.png", "run.json", "summary.json", "eval.json", "eval.md",
)


class ResumeMismatchError(ValueError):
    """The run directory holds a run whose configuration differs from the requested one."""


class InitMismatchError(ValueError):
    """The warm-start checkpoint describes another model than the run trains."""


def warm_start_weights(cfg: ResWorldConfig, path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """The state_dict of checkpoint ``path`` and its hash, refused unless its model config is ``cfg``'s.

    Loss weights may differ (they shape the objective, not the network).
    """
    stored, tensors, _ = read_checkpoint(path)
    diffs = identity_differences({**stored.to_dict(), "loss": None}, {**cfg.to_dict(), "loss": None})
    if diffs:
        raise InitMismatchError(f"{path} holds another model than this run trains ({'; '.join(diffs)}); "
                                "give the flags it was trained with (resworld info --checkpoint shows its config)")
    return tensors, state_dict_sha256(tensors)


class DeviceUnavailableError(ValueError):
    """The requested device does not exist on this machine (CUDA asked for, none there)."""


def device_name(text: str) -> str:
    """``cpu``, ``cuda`` or ``cuda:N`` (the ``--device`` flags' type); anything else is a ValueError."""
    if text == "cpu" or text == "cuda" or (text.startswith("cuda:") and text[5:].isdigit()):
        return text
    raise ValueError(f"device must be cpu, cuda or cuda:N, not {text!r}")


def resolve_device(name: str) -> torch.device:
    """The ``torch.device`` for ``name`` (``cuda``: the current one, with its index), checked to exist
    (:class:`DeviceUnavailableError` if not)."""
    device = torch.device(device_name(name))
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "no CUDA"
            raise DeviceUnavailableError(
                f"--device {name} asks for CUDA, but torch.cuda.is_available() is false here "
                f"(torch {torch.__version__}, built with {build}); train with --device cpu, or on a machine with a GPU "
                "and a CUDA build of torch")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise DeviceUnavailableError(f"--device {name}: this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})")
        if device.index is None:  # the current one, named: the run records which
            device = torch.device("cuda", torch.cuda.current_device())
    return device


def to_cpu(value: Any) -> Any:
    """``value`` with every tensor in it (nested in dicts, lists, tuples) on the CPU (the files' layout)."""
    if isinstance(value, torch.Tensor):
        return value.cpu()
    if isinstance(value, dict):
        return type(value)((k, to_cpu(v)) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return type(value)(to_cpu(v) for v in value)
    return value


def device_planner(model: nn.Module, device: torch.device):
    """:func:`model.evaluate.module_planner` for a model on ``device``: numpy in, numpy out."""
    from model.evaluate import TRAJECTORY_KEYS, module_planner

    if device.type == "cpu":
        return module_planner(model)
    model.eval()

    def plan(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        with torch.no_grad():
            out = model(**{k: torch.from_numpy(np.ascontiguousarray(batch[k])).to(device) for k in INPUT_KEYS})
        return {k: getattr(out, k).cpu().numpy() for k in TRAJECTORY_KEYS}

    return plan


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
        floats, sources = [], []
        for key, value in self.model.state_dict().items():
            if value.dtype.is_floating_point:
                floats.append(value)
                sources.append(src[key].detach())
            else:
                value.copy_(src[key])
        # one fused kernel per tensor group on CUDA; on the CPU the per-tensor mul_ and add_
        torch._foreach_mul_(floats, d)
        torch._foreach_add_(floats, sources, alpha=1.0 - d)


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, torch.Tensor]:
    """Stack per-sample numpy dicts into batch tensors."""
    out: dict[str, torch.Tensor] = {}
    optional = [k for k in ("depth", "next_images", "next_ego_to_global", "next_valid") if k in samples[0]]
    for key in list(INPUT_KEYS) + ["gt_future", "gt_valid"] + optional:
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
    inputs = {k: batch[k] for k in INPUT_KEYS}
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
    evals: list[dict[str, float]] = field(default_factory=list)
    train_seconds: float = 0.0  # all invocations of this run together


def run_identity(cfg: ResWorldConfig, tc: TrainConfig, num_samples: int) -> dict[str, Any]:
    """What a run computes: a resumed run must match it exactly."""
    train = {k: v for k, v in asdict(tc).items() if k not in OPERATIONAL_FIELDS}
    # through JSON, as it is stored: tuples read back as lists
    return json.loads(json.dumps({"model_config": cfg.to_dict(), "train_config": train, "samples": num_samples}))


def identity_differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """``key: old -> new`` for every leaf that differs between two nested dicts."""
    out = []
    for key in sorted(set(old) | set(new), key=str):
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(identity_differences(a, b, name + "."))
        elif a != b:
            out.append(f"{name}: {a!r} -> {b!r}")
    return out


def format_duration(seconds: float) -> str:
    """``1h 02m 03s``, ``4m 05s``, ``7s``."""
    total = int(round(max(seconds, 0.0)))
    h, rem = divmod(total, 3600)
    m, sec = divmod(rem, 60)
    if h:
        return f"{h}h {m:02d}m {sec:02d}s"
    if m:
        return f"{m}m {sec:02d}s"
    return f"{sec}s"


def progress_line(step: int, total: int, done: int, elapsed_s: float, batch_size: int, row: dict[str, float]) -> str:
    """One progress line: position, rates and ETA over this invocation's ``done`` steps, losses.

    ``step 120/600 (20.0 %) | 0.58 steps/s | 4.6 samples/s | elapsed 3m 27s | ETA 13m 48s |
    loss 1.234 (plan 0.456, prior 0.432, depth 0.301, future 0.000)`` (one line)
    """
    rate = done / elapsed_s if elapsed_s > 0 else 0.0
    eta = format_duration((total - step) / rate) if rate > 0 else "-"
    names = (("plan", "plan"), ("prior", "plan_prior"), ("depth", "depth"), ("future", "future"))
    terms = ", ".join(f"{name} {row[key]:.3f}" for name, key in names)
    return (
        f"step {step}/{total} ({100.0 * step / max(total, 1):.1f} %) | {rate:.2f} steps/s | {rate * batch_size:.1f} samples/s"
        f" | elapsed {format_duration(elapsed_s)} | ETA {eta} | loss {row['total']:.3f} ({terms})"
    )


def machine_description(device: torch.device | None = None) -> dict[str, Any]:
    """The machine a run's compute was spent on (for ``summary.json``), and the device it trained on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    out = {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "device": str(device or torch.device("cpu")),
    }
    if device is not None and device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(device)
        out["cuda"] = torch.version.cuda
    return out


class Subset(Sequence):
    """A view of some samples of a sequence, assembled on access (samples hold images: no copies kept)."""

    def __init__(self, samples: Sequence[dict[str, Any]], indices: Sequence[int]):
        self.samples, self.indices = samples, [int(i) for i in indices]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.samples[self.indices[i]]


def eval_subset(samples: Sequence[dict[str, Any]], count: int) -> Subset:
    """``count`` evenly spaced samples (all when ``count`` is 0 or at least the split)."""
    n = len(samples)
    indices = range(n) if count <= 0 or count >= n else np.unique(np.linspace(0, n - 1, count).round().astype(int))
    return Subset(samples, list(indices))


class Trainer:
    """Runs (or resumes) one training run into ``out_dir``.

    A directory holding ``last.pt`` resumes from it if its run has the same identity
    (model config, train config but for the operational fields, sample count);
    otherwise :class:`ResumeMismatchError`. ``fresh=True`` removes the run's files
    first and starts over.

    Files: ``last.pt`` (resumable: weights, EMA, optimiser, step, run identity;
    tensors and plain values only), ``model.safetensors`` / ``ema.safetensors``
    (loadable checkpoints), ``log.jsonl`` / ``log.csv`` (per step), ``eval_log.jsonl``
    / ``eval_log.csv`` (per evaluation), ``curves.png``, ``run.json`` (configs),
    ``summary.json`` (compute).

    Args:
        val_samples: validation samples for the evaluations during training (None: none).
        fresh: remove the run's files first and start over.
        clock: seconds, monotonic (injected in tests).
        log: where progress lines go.
        device: where the model, optimiser state, EMA and batches live (``cpu``,
            ``cuda``, ``cuda:N``; :func:`resolve_device` checks it). Not part of the run's
            identity: like ``threads``, it changes float rounding, not the recipe.
    """

    def __init__(
        self,
        cfg: ResWorldConfig,
        tc: TrainConfig,
        samples: Sequence[dict[str, Any]],
        out_dir: str | Path,
        val_samples: Sequence[dict[str, Any]] | None = None,
        fresh: bool = False,
        clock: Callable[[], float] = time.perf_counter,
        log: Callable[[str], None] = print,
        device: str | torch.device = "cpu",
    ):
        self.cfg, self.tc, self.samples = cfg, tc, samples
        self.device = resolve_device(str(device))
        self.val_samples = eval_subset(val_samples, tc.eval_samples) if val_samples is not None else None
        self.clock, self.log = clock, log
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if fresh:
            for name in RUN_FILES:
                (self.out_dir / name).unlink(missing_ok=True)
        if tc.threads:
            torch.set_num_threads(tc.threads)
        if self.device.type == "cuda":  # float32 as on the CPU: TF32 would change the recipe's arithmetic
            torch.backends.cuda.matmul.allow_tf32 = False
            torch.backends.cudnn.allow_tf32 = False
            torch.cuda.set_device(self.device)
        torch.manual_seed(tc.seed)  # every device's generator
        np.random.seed(tc.seed)
        random.seed(tc.seed)
        self.identity = run_identity(cfg, tc, len(samples))
        self.model = ResWorld(cfg).train()
        if tc.init:
            weights, digest = warm_start_weights(cfg, tc.init)
            self.model.load_state_dict(weights, strict=True)
            self.identity["train_config"]["init"] = f"sha256:{digest}"
        if tc.channels_last:
            self.model.to(memory_format=torch.channels_last)
        self.model.to(self.device)  # initialised on the CPU: the same weights on every device
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        self.ema = EMA(self.model, tc.ema_decay, tc.ema_ramp)
        self.state = TrainState()
        self.order = sample_order(len(samples), tc.steps, tc.batch_size, tc.seed)
        self.resumed_from: int | None = None
        self.eval_seconds = 0.0  # of the current invocation
        resume = self.out_dir / "last.pt"
        if resume.is_file():
            self._load(resume)
            self.resumed_from = self.state.step

    def _save(self) -> None:
        blob = {
            "model": self.model.state_dict(),
            "ema": self.ema.model.state_dict(),
            "ema_updates": self.ema.updates,
            "optimizer": self.optimizer.state_dict(),
            "step": self.state.step,
            "torch_rng": torch.get_rng_state(),
            # dropout's generator on CUDA (empty on the CPU, where torch_rng is that generator)
            "cuda_rng": torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else torch.empty(0, dtype=torch.uint8),
            "identity": json.dumps(self.identity, sort_keys=True),
            "train_seconds": self.state.train_seconds,
        }
        tmp = self.out_dir / "last.pt.tmp"
        torch.save(to_cpu(blob), tmp)
        tmp.replace(self.out_dir / "last.pt")

    def _load(self, path: Path) -> None:
        blob = torch.load(str(path), map_location="cpu", weights_only=True)
        self._check_identity(blob, path)
        self.model.load_state_dict(blob["model"])
        self.ema.model.load_state_dict(blob["ema"])
        self.ema.updates = int(blob["ema_updates"])
        self.optimizer.load_state_dict(blob["optimizer"])
        self.state.step = int(blob["step"])
        self.state.train_seconds = float(blob.get("train_seconds", 0.0))
        torch.set_rng_state(blob["torch_rng"])
        cuda_rng = blob.get("cuda_rng")
        if self.device.type == "cuda" and cuda_rng is not None and cuda_rng.numel():
            torch.cuda.set_rng_state(cuda_rng, self.device)
        self.state.history = self._read_rows("log.jsonl")
        self.state.evals = self._read_rows("eval_log.jsonl")

    def _check_identity(self, blob: dict[str, Any], path: Path) -> None:
        if "identity" in blob:
            stored = json.loads(blob["identity"])
        else:  # checkpoints written before the identity was stored: run.json has it
            run = self.out_dir / "run.json"
            if not run.is_file():
                raise ResumeMismatchError(f"{path} records no run configuration; start over with --fresh (fresh=True)")
            meta = json.loads(run.read_text())
            stored = run_identity(ResWorldConfig.from_dict(meta["model_config"]), TrainConfig(**meta["train_config"]), meta["samples"])
        stored["train_config"] = {**STORED_BEFORE, **stored["train_config"]}
        diffs = identity_differences(stored, self.identity)
        if diffs:
            shown = "; ".join(diffs[:8]) + (f"; and {len(diffs) - 8} more" if len(diffs) > 8 else "")
            raise ResumeMismatchError(
                f"{self.out_dir} holds a run with another configuration ({shown}); it was not resumed. "
                "Start it over with --fresh (fresh=True), or train into another directory."
            )

    def _read_rows(self, name: str) -> list[dict[str, float]]:
        path = self.out_dir / name
        if not path.is_file():
            return []
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        return [r for r in rows if r["step"] <= self.state.step]

    def run(self, progress: bool = True, stop_at: int | None = None) -> ResWorld:
        """Train to ``tc.steps`` (or pause at ``stop_at`` with a resumable checkpoint)."""
        tc = self.tc
        end = tc.steps if stop_at is None else min(stop_at, tc.steps)
        meta = {"model_config": self.cfg.to_dict(), "train_config": asdict(tc), "samples": len(self.samples), "device": str(self.device)}
        (self.out_dir / "run.json").write_text(json.dumps(meta, indent=2))
        if progress and self.resumed_from is not None:
            self.log(f"resuming {self.out_dir} at step {self.resumed_from}/{tc.steps}")
        started = mark = self.clock()  # this invocation; the last addition to train_seconds
        seconds_before, done = self.state.train_seconds, 0
        self.eval_seconds = 0.0
        batches = self._batches(self.state.step, end)
        pending: list[tuple[int, float, torch.Tensor]] = []  # steps whose numbers are still on the device
        while self.state.step < end:
            step = self.state.step
            lr = lr_at(step, tc)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            batch = next(batches)
            losses = step_loss(self.model, batch, tc.depth_loss, tc.history_grad)
            self.optimizer.zero_grad(set_to_none=True)
            losses.total.backward()
            grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), tc.grad_clip)
            self.optimizer.step()
            self.ema.update(self.model)
            self.state.step += 1
            done += 1
            pending.append((self.state.step, lr, torch.stack([grad_norm.detach(), *(v.detach() for v in losses)])))
            log_now = progress and (self.state.step % max(tc.log_every, 1) == 0 or self.state.step == end)
            eval_now = bool(tc.eval_every) and self.state.step % tc.eval_every == 0 and self.state.step < tc.steps
            save_now = self.state.step % tc.checkpoint_every == 0 or self.state.step == tc.steps
            # reading a number back waits for the device: on CUDA only when one is needed
            if log_now or eval_now or save_now or self.state.step == end or self.device.type == "cpu":
                self._read_back(pending, ("grad_norm", *losses._fields))
            if log_now:
                row = self.state.history[-1]
                self.log(progress_line(self.state.step, tc.steps, done, self.clock() - started, tc.batch_size, row))
            if eval_now:
                self._evaluate(progress)
            if save_now:
                now = self.clock()
                self.state.train_seconds, mark = self.state.train_seconds + now - mark, now
                self._write_logs()
                self._save()
        batches.close()  # its thread, if any, ends here
        self.state.train_seconds += self.clock() - mark
        self._write_logs()
        if self.state.step < tc.steps:  # paused
            self._save()
            self._write_summary(done, self.state.train_seconds - seconds_before)
            return self.ema.model
        if self.val_samples is not None and (not self.state.evals or self.state.evals[-1]["step"] != self.state.step):
            self._evaluate(progress)
            self._write_logs()
        save_checkpoint(self.model, self.out_dir / "model.safetensors", source="train", step=str(self.state.step))
        save_checkpoint(self.ema.model, self.out_dir / "ema.safetensors", source="train-ema", step=str(self.state.step))
        self._write_summary(done, self.state.train_seconds - seconds_before)
        self._plot()
        return self.ema.model

    def _batches(self, start: int, end: int) -> Iterator[dict[str, torch.Tensor]]:
        """The batches of steps ``start`` to ``end - 1``, on the device.

        On the CPU each is assembled when its step asks for it. On CUDA a thread
        assembles the next one in pinned memory while the current step runs, and the
        copy to the GPU does not wait for the host.
        """
        if self.device.type == "cpu":
            for step in range(start, end):
                yield collate([self.samples[i] for i in self.order[step]])
            return

        def pinned(step: int) -> dict[str, torch.Tensor]:
            return {k: v.pin_memory() for k, v in collate([self.samples[i] for i in self.order[step]]).items()}

        with ThreadPoolExecutor(max_workers=1) as pool:
            ahead = pool.submit(pinned, start) if start < end else None
            for step in range(start, end):
                batch = ahead.result()
                ahead = pool.submit(pinned, step + 1) if step + 1 < end else None
                yield {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

    def _read_back(self, pending: list[tuple[int, float, torch.Tensor]], names: tuple[str, ...]) -> None:
        """Append the pending steps' rows (step, lr, then ``names``) to the history: one copy from the device."""
        if not pending:
            return
        values = torch.stack([v for _, _, v in pending]).tolist()
        for (step, lr, _), row_values in zip(pending, values):
            self.state.history.append({"step": step, "lr": lr, **dict(zip(names, row_values))})
        pending.clear()

    def _evaluate(self, progress: bool) -> None:
        """Validation metrics of the EMA model (final and prior trajectory) at this step."""
        from model.evaluate import evaluate

        begin = self.clock()
        result = evaluate(device_planner(self.ema.model, self.device), self.val_samples)
        row: dict[str, float] = {"step": self.state.step, "samples": result["samples"]}
        for r in result["rows"]:
            if r["method"] in ("model", "prior"):
                name = "final" if r["method"] == "model" else "prior"
                row[f"{name}_l2_avg_{r['style']}"] = r["l2"]["avg"]
                row[f"{name}_collision_avg_{r['style']}"] = r["collision"]["avg"]
        self.state.evals.append(row)
        self.eval_seconds += self.clock() - begin
        if progress:
            self.log(
                f"eval step {row['step']} on {row['samples']} samples | L2 avg (UniAD) final {row['final_l2_avg_uniad']:.3f} m,"
                f" prior {row['prior_l2_avg_uniad']:.3f} m | CR avg (UniAD) final {row['final_collision_avg_uniad']:.2f} %"
            )

    def _write_logs(self) -> None:
        for stem, rows in (("log", self.state.history), ("eval_log", self.state.evals)):
            if not rows:
                continue
            (self.out_dir / f"{stem}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
            with open(self.out_dir / f"{stem}.csv", "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)

    def _write_summary(self, steps_now: int, seconds_now: float) -> None:
        """``summary.json``: the run's compute (all invocations, and the last one) and its machine."""
        tc, total_s = self.tc, self.state.train_seconds
        summary = {
            "finished": self.state.step >= tc.steps,
            "steps": self.state.step,
            "total_steps": tc.steps,
            "batch_size": tc.batch_size,
            "samples_seen": self.state.step * tc.batch_size,
            "training_samples": len(self.samples),
            "epochs": self.state.step * tc.batch_size / max(len(self.samples), 1),
            "seconds": round(total_s, 3),
            "minutes": round(total_s / 60.0, 2),
            "steps_per_s": self.state.step / total_s if total_s > 0 else None,
            "samples_per_s": self.state.step * tc.batch_size / total_s if total_s > 0 else None,
            "last_invocation": {
                "resumed_from_step": self.resumed_from,
                "steps": steps_now,
                "seconds": round(seconds_now, 3),
                "eval_seconds": round(self.eval_seconds, 3),
            },
            "evaluations": len(self.state.evals),
            "machine": machine_description(self.device),
        }
        (self.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    def _plot(self) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = self.state.history
        steps = [r["step"] for r in rows]
        fig, axes = plt.subplots(1, 3, figsize=(15, 4))
        for key in ("total", "plan", "plan_prior", "depth", "future"):
            values = [r[key] for r in rows]
            if any(v > 0 for v in values):  # log scale: terms that are off stay out
                axes[0].plot(steps, _smooth(values), label=key)
        axes[0].set_yscale("log")
        axes[0].set_xlabel("step")
        axes[0].set_title("loss (smoothed)")
        axes[0].legend()
        axes[1].plot(steps, [r["lr"] for r in rows])
        axes[1].set_xlabel("step")
        axes[1].set_title("learning rate")
        evals = self.state.evals
        if evals:
            at = [r["step"] for r in evals]
            for name in ("final", "prior"):
                for style, marker in (("uniad", "o"), ("vad", "s")):
                    axes[2].plot(at, [r[f"{name}_l2_avg_{style}"] for r in evals], marker=marker, label=f"{name} ({style})")
            axes[2].legend()
        axes[2].set_xlabel("step")
        axes[2].set_title("validation L2 avg (m), EMA model")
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
