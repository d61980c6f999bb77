"""``resworld ablation``: the paper's Table 3 switches trained side by side on one dataset.

    resworld ablation --data data/synth-tiny --out runs/ablation --steps 300 --ego-status

Loads the samples once, trains each variant with the same recipe and seed
(``resworld train`` settings), evaluates each EMA model on the validation split
and writes ``ablation.json`` and ``ablation.md``. Variants: ``baseline`` (no
TR-World, no FGTR), ``tr-world``, ``fgtr``, ``full``, and ``full+future``
(future supervision on B_future). Each variant's run directory resumes like
``resworld train --out`` (``--fresh`` starts them over); ``--eval-every`` writes
each run's validation curve (final and prior trajectory) while it trains.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from model.cli_train import VARIANTS, add_loss_arguments, with_loss_arguments
from model.config import CONFIGS, get_config
from model.train import ResumeMismatchError, TrainConfig, Trainer

ALL = ("baseline", "tr-world", "fgtr", "full", "full+future")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="tiny", choices=sorted(CONFIGS))
    parser.add_argument("--data", required=True, help="synthetic dataset directory")
    parser.add_argument("--out", required=True, help="directory for one run per variant and the table")
    parser.add_argument("--variants", default=",".join(ALL), help=f"comma-separated subset of {', '.join(ALL)}")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--warmup-steps", type=int, default=TrainConfig.warmup_steps)
    parser.add_argument("--ema-ramp", type=float, default=TrainConfig.ema_ramp, help="EMA decay ramp in updates")
    add_loss_arguments(parser)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ego-status", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--residual-refinement", action="store_true", help="every variant with final = prior + MLP correction")
    parser.add_argument("--eval-every", type=int, default=0, help="validation metrics every N steps into each run's eval_log")
    parser.add_argument("--fresh", action="store_true", help="start every variant's run over instead of resuming it")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from clients.world import SynthDataset
    from model.data import SampleTable
    from model.evaluate import evaluate, module_planner

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in ALL]
    if unknown:
        raise SystemExit(f"resworld ablation: unknown variants {unknown}; choose from {ALL}")
    base = get_config(args.config).replace(flags__ego_status=args.ego_status, flags__residual_refinement=args.residual_refinement)
    base = with_loss_arguments(base, args)
    dataset = SynthDataset(args.data)
    train = SampleTable(dataset, "train", base.num_frames - 1, wrap_yaw=base.can_bus_wrap_yaw, can_bus_rotation=base.can_bus_rotation)
    val = SampleTable(dataset, "val", base.num_frames - 1, require_future=True, wrap_yaw=base.can_bus_wrap_yaw, can_bus_rotation=base.can_bus_rotation)
    tc = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                     warmup_steps=args.warmup_steps, ema_ramp=args.ema_ramp, eval_every=args.eval_every)
    out = Path(args.out)
    rows = []
    for name in variants:
        cfg = base.replace(**VARIANTS[name.split("+")[0]], flags__future_supervision=name.endswith("+future"))
        start = time.perf_counter()
        try:
            trainer = Trainer(cfg, tc, train, out / name.replace("+", "-"), val_samples=val if args.eval_every else None,
                              fresh=args.fresh, log=lambda line, n=name: print(f"[{n}] {line}", flush=True))
        except ResumeMismatchError as exc:
            print(f"resworld ablation: {exc}", file=sys.stderr)
            return 2
        model = trainer.run(progress=not args.no_progress)
        result = evaluate(module_planner(model), val)
        row = {"variant": name, "train_s": round(time.perf_counter() - start, 1), "samples": result["samples"]}
        for r in result["rows"]:
            if r["method"] in ("model", "prior"):
                key = "final" if r["method"] == "model" else "prior"
                row[f"{key}_{r['style']}"] = {"l2_avg": r["l2"]["avg"], "collision_avg": r["collision"]["avg"]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    (out / "ablation.json").write_text(json.dumps({"steps": args.steps, "rows": rows}, indent=2) + "\n")
    (out / "ablation.md").write_text(markdown(rows, args.steps) + "\n")
    print(markdown(rows, args.steps))
    return 0


def markdown(rows: list[dict], steps: int) -> str:
    lines = [
        "| variant | L2 avg (UniAD) | CR avg % (UniAD) | L2 avg (VAD) | CR avg % (VAD) | prior L2 avg (UniAD) | final - prior (UniAD) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        u, v, p = r["final_uniad"], r["final_vad"], r["prior_uniad"]
        lines.append(
            f"| {r['variant']} | {u['l2_avg']:.3f} | {u['collision_avg']:.2f} | {v['l2_avg']:.3f} | {v['collision_avg']:.2f} | {p['l2_avg']:.3f}"
            f" | {u['l2_avg'] - p['l2_avg']:+.3f} |"
        )
    lines.append(f"\n{steps} training steps per variant; {rows[0]['samples'] if rows else 0} validation samples.")
    return "\n".join(lines)
