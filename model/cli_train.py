"""``resworld train``: generate (optionally) a synthetic dataset, train, evaluate, ship.

    resworld train --config tiny --synth-scenes 60 --synth-seed 0 --data data/synth \
        --out runs/tiny --steps 2000 --ship weights/tiny.safetensors

A run directory that holds ``last.pt`` is resumed when its run has the same
configuration (model, recipe, sample count), refused with the differences named
when it does not; ``--fresh`` starts it over. Run the same command again after an
interruption and it continues where it stopped. ``--device cuda`` trains on the GPU
(the samples are still read and assembled on the CPU); asked for where
``torch.cuda.is_available()`` is false, it is refused with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import fields
from pathlib import Path
from typing import Any

from model.checkpoint import CheckpointError
from model.config import CONFIGS, LossConfig, ResWorldConfig, get_config
from model.train import DeviceUnavailableError, InitMismatchError, ResumeMismatchError, TrainConfig, Trainer, device_name, device_planner, resolve_device

VARIANTS = {  # the paper's Table 3 ablation
    "full": {"flags__use_tr_world": True, "flags__use_fgtr": True},
    "baseline": {"flags__use_tr_world": False, "flags__use_fgtr": False},
    "tr-world": {"flags__use_tr_world": True, "flags__use_fgtr": False},
    "fgtr": {"flags__use_tr_world": False, "flags__use_fgtr": True},
}


def add_loss_arguments(parser: argparse.ArgumentParser) -> None:
    """``--plan-weight`` etc.: the objective's weights (``model.config.LossConfig``; default: the released ones)."""
    for f in fields(LossConfig):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=float, default=None, dest=f"loss_{f.name}",
                            help=f"loss weight (default {f.default:g})")


def with_loss_arguments(cfg: ResWorldConfig, args: argparse.Namespace) -> ResWorldConfig:
    """The config with the loss weights given on the command line."""
    changes = {f"loss__{f.name}": getattr(args, f"loss_{f.name}") for f in fields(LossConfig) if getattr(args, f"loss_{f.name}") is not None}
    return cfg.replace(**changes) if changes else cfg


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="tiny", choices=sorted(CONFIGS))
    parser.add_argument("--data", required=True, help="synthetic dataset directory (written first if --synth-scenes)")
    parser.add_argument("--out", required=True, help="run directory (resumes the run it holds if the configuration matches)")
    parser.add_argument("--fresh", action="store_true", help="remove the run in --out and start over")
    parser.add_argument("--synth-scenes", type=int, default=0, help="generate this many scenes into --data first")
    parser.add_argument("--synth-seed", type=int, default=0)
    parser.add_argument("--synth-frames", type=int, default=None, help="keyframes per scene")
    parser.add_argument("--variant", choices=sorted(VARIANTS), default="full")
    parser.add_argument("--temporal-mode", choices=["project", "warp"], default=None)
    parser.add_argument("--ego-status", action=argparse.BooleanOptionalAction, default=None)
    parser.add_argument("--future-supervision", action="store_true", help="L1 of B_future against the next frame's BEV (ablation)")
    parser.add_argument("--residual-refinement", action="store_true", help="final = prior + MLP correction (experiment)")
    parser.add_argument("--ship", default=None, help="copy the EMA checkpoint here when done")
    parser.add_argument("--no-eval", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    add_device_argument(parser)
    add_loss_arguments(parser)
    add_recipe_arguments(parser)


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    """``--device cpu|cuda|cuda:N`` (default cpu); whether it exists is checked when the command runs."""

    def device(text: str) -> str:
        try:
            return device_name(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parser.add_argument("--device", type=device, default="cpu", metavar="{cpu,cuda,cuda:N}",
                        help="where the model, optimiser state and batches live (default cpu); data loading stays on the CPU")


RECIPE_TEXT_HELP = {"init": "warm start: begin from this checkpoint's weights (same model config) instead of a fresh initialisation"}


def add_recipe_arguments(parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    """``--steps``, ``--lr``, ... : one flag per ``TrainConfig`` field (default: the field's)."""
    for f in fields(TrainConfig):
        if f.name in skip:
            continue
        flag, dest = f"--{f.name.replace('_', '-')}", f"tc_{f.name}"
        if isinstance(f.default, bool):  # --depth-loss / --no-depth-loss (type=bool would read "False" as true)
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, dest=dest,
                                help=f"(default {'on' if f.default else 'off'})")
        elif isinstance(f.default, str):
            parser.add_argument(flag, default=None, dest=dest, metavar=f.name.upper(), help=RECIPE_TEXT_HELP.get(f.name))
        else:
            parser.add_argument(flag, type=type(f.default), default=None, dest=dest, metavar=f.name.upper(),
                                help=f"(default {f.default:g})")


def recipe_from(args: argparse.Namespace, **overrides: Any) -> TrainConfig:
    """The ``TrainConfig`` the recipe flags ask for (fields not given keep their defaults)."""
    given = {f.name: getattr(args, f"tc_{f.name}") for f in fields(TrainConfig) if getattr(args, f"tc_{f.name}", None) is not None}
    return TrainConfig(**{**given, **overrides})


def run(args: argparse.Namespace) -> int:
    from resworld_data.world import RenderConfig, SynthDataset, write_dataset
    from resworld_data.samples import SampleTable
    from model.checkpoint import load_checkpoint
    from model.evaluate import evaluate, markdown_table

    start = time.perf_counter()
    try:
        device = resolve_device(args.device)
    except DeviceUnavailableError as exc:
        print(f"resworld train: {exc}", file=sys.stderr)
        return 2
    cfg = get_config(args.config).replace(**VARIANTS[args.variant])
    if args.temporal_mode:
        cfg = cfg.replace(flags__temporal_mode=args.temporal_mode)
    if args.ego_status is not None:
        cfg = cfg.replace(flags__ego_status=args.ego_status)
    if args.future_supervision:
        cfg = cfg.replace(flags__future_supervision=True)
    if args.residual_refinement:
        cfg = cfg.replace(flags__residual_refinement=True)
    cfg = with_loss_arguments(cfg, args)
    tc = recipe_from(args)
    if args.synth_scenes:
        if not (Path(args.data) / "index.json").is_file():
            render = RenderConfig(height=cfg.image.height, width=cfg.image.width)
            write_dataset(args.data, args.synth_scenes, args.synth_seed, frames_per_scene=args.synth_frames, render=render)
        print(f"data ready in {time.perf_counter() - start:.0f}s: {args.data}", flush=True)
    dataset = SynthDataset(args.data)
    train = SampleTable(dataset, "train", cfg.num_frames - 1, wrap_yaw=cfg.can_bus_wrap_yaw, can_bus_rotation=cfg.can_bus_rotation)
    val = None
    if not args.no_eval:
        val = SampleTable(dataset, "val", cfg.num_frames - 1, require_future=True, wrap_yaw=cfg.can_bus_wrap_yaw, can_bus_rotation=cfg.can_bus_rotation)
    print(f"{len(train)} training samples loaded ({time.perf_counter() - start:.0f}s)", flush=True)
    try:
        trainer = Trainer(cfg, tc, train, args.out, val_samples=val, fresh=args.fresh, log=lambda line: print(line, flush=True),
                          device=device)
    except (ResumeMismatchError, InitMismatchError, CheckpointError) as exc:
        print(f"resworld train: {exc}", file=sys.stderr)
        return 2
    trainer.run(progress=not args.no_progress)
    out = Path(args.out)
    if args.ship:
        Path(args.ship).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / "ema.safetensors", args.ship)
    if val is not None:
        _, shipped = load_checkpoint(out / "ema.safetensors")  # the file shipped, not the model in memory
        result = evaluate(device_planner(shipped.to(device), device), val)
        (out / "eval.json").write_text(json.dumps(result, indent=2))
        (out / "eval.md").write_text(markdown_table(result) + "\n")
        print(markdown_table(result))
    print(f"done in {time.perf_counter() - start:.0f}s")
    return 0
