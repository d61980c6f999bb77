"""``resworld ablation``: the paper's Table 3 switches trained side by side on one dataset.

    resworld ablation --data data/synth-tiny --out runs/ablation --steps 300 --seeds 0,1

Loads the samples once, trains each variant with the same recipe (``resworld
train``'s recipe flags) for each seed, evaluates each EMA model on the validation
split and writes ``ablation.json`` (one row per run, and per variant the mean and
spread over the seeds) and ``ablation.md``. Variants: ``baseline`` (no TR-World,
no FGTR), ``tr-world``, ``fgtr``, ``full``, and ``full+future`` (future
supervision on B_future). Run ``<variant>-s<seed>`` resumes like ``resworld train
--out`` (``--fresh`` starts them over): a long ablation continues where it stopped
when the same command is run again, and runs already complete are only evaluated.
``--eval-every`` writes each run's validation curve (final and prior trajectory).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from model.cli_train import VARIANTS, add_loss_arguments, add_recipe_arguments, recipe_from, with_loss_arguments
from model.config import CONFIGS, get_config
from model.train import ResumeMismatchError, Trainer

ALL = ("baseline", "tr-world", "fgtr", "full", "full+future")
# the table's columns: (json key, heading, format)
COLUMNS = (
    ("final_uniad_l2", "L2 avg (UniAD)", "{:.3f}"),
    ("final_uniad_collision", "CR avg % (UniAD)", "{:.2f}"),
    ("final_vad_l2", "L2 avg (VAD)", "{:.3f}"),
    ("final_vad_collision", "CR avg % (VAD)", "{:.2f}"),
    ("prior_vad_l2", "prior L2 avg (VAD)", "{:.3f}"),
    ("gain_vad_pct", "final vs prior (VAD)", "{:+.1f} %"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="tiny", choices=sorted(CONFIGS))
    parser.add_argument("--data", required=True, help="synthetic dataset directory")
    parser.add_argument("--out", required=True, help="directory for one run per variant and seed, and the table")
    parser.add_argument("--variants", default=",".join(ALL), help=f"comma-separated subset of {', '.join(ALL)}")
    parser.add_argument("--seeds", default="0", help="comma-separated seeds; every variant trains once per seed")
    parser.add_argument("--ego-status", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--residual-refinement", action="store_true", help="every variant with final = prior + MLP correction")
    add_loss_arguments(parser)
    add_recipe_arguments(parser, skip=("seed",))
    parser.add_argument("--fresh", action="store_true", help="start every run over instead of resuming it")
    parser.add_argument("--no-progress", action="store_true")


def parse_list(text: str, what: str, allowed: tuple[str, ...] | None = None) -> list[str]:
    items = [v.strip() for v in text.split(",") if v.strip()]
    if not items:
        raise SystemExit(f"resworld ablation: --{what} names nothing")
    unknown = [v for v in items if allowed is not None and v not in allowed]
    if unknown:
        raise SystemExit(f"resworld ablation: unknown {what} {unknown}; choose from {allowed}")
    return items


def run(args: argparse.Namespace) -> int:
    from resworld_data.world import SynthDataset
    from resworld_data.samples import SampleTable
    from model.evaluate import evaluate, module_planner

    variants = parse_list(args.variants, "variants", ALL)
    try:
        seeds = [int(v) for v in parse_list(args.seeds, "seeds")]
    except ValueError:
        raise SystemExit(f"resworld ablation: --seeds takes comma-separated integers, not {args.seeds!r}") from None
    base = get_config(args.config).replace(flags__ego_status=args.ego_status, flags__residual_refinement=args.residual_refinement)
    base = with_loss_arguments(base, args)
    dataset = SynthDataset(args.data)
    train = SampleTable(dataset, "train", base.num_frames - 1, wrap_yaw=base.can_bus_wrap_yaw, can_bus_rotation=base.can_bus_rotation)
    val = SampleTable(dataset, "val", base.num_frames - 1, require_future=True, wrap_yaw=base.can_bus_wrap_yaw, can_bus_rotation=base.can_bus_rotation)
    out = Path(args.out)
    rows = []
    for name in variants:
        cfg = base.replace(**VARIANTS[name.split("+")[0]], flags__future_supervision=name.endswith("+future"))
        for seed in seeds:
            tc = recipe_from(args, seed=seed)
            tag = f"{name}/s{seed}"
            try:
                trainer = Trainer(cfg, tc, train, out / f"{name.replace('+', '-')}-s{seed}", val_samples=val if tc.eval_every else None,
                                  fresh=args.fresh, log=lambda line, t=tag: print(f"[{t}] {line}", flush=True))
            except ResumeMismatchError as exc:
                print(f"resworld ablation: {exc}", file=sys.stderr)
                return 2
            model = trainer.run(progress=not args.no_progress)
            row = {"variant": name, "seed": seed, "train_min": round(trainer.state.train_seconds / 60, 1),
                   **result_columns(evaluate(module_planner(model), val))}
            rows.append(row)
            print(json.dumps(row), flush=True)
    steps = recipe_from(args).steps
    summary = summarise(rows)
    (out / "ablation.json").write_text(json.dumps({"steps": steps, "seeds": seeds, "rows": rows, "variants": summary}, indent=2) + "\n")
    (out / "ablation.md").write_text(markdown(summary, steps, seeds, rows[0]["samples"]) + "\n")
    print(markdown(summary, steps, seeds, rows[0]["samples"]))
    return 0


def result_columns(result: dict[str, Any]) -> dict[str, float]:
    """One run's table columns from its ``evaluate`` result."""
    row: dict[str, Any] = {"samples": result["samples"]}
    for r in result["rows"]:
        if r["method"] in ("model", "prior"):
            key = "final" if r["method"] == "model" else "prior"
            row[f"{key}_{r['style']}_l2"] = r["l2"]["avg"]
            row[f"{key}_{r['style']}_collision"] = r["collision"]["avg"]
    for style in ("vad", "uniad"):
        gain = result["refinement"][style]  # the model gives its prior: the interval over scenes is there
        row[f"gain_{style}_pct"] = gain["change_pct"]
        row[f"gain_{style}_ci95_pct"] = gain["ci95_pct"]
    return row


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per variant (in the order trained): every column's mean, min and max over the seeds."""
    out = []
    for name in dict.fromkeys(r["variant"] for r in rows):
        runs = [r for r in rows if r["variant"] == name]
        entry: dict[str, Any] = {"variant": name, "seeds": [r["seed"] for r in runs], "train_min": sum(r["train_min"] for r in runs)}
        for key in [k for k, v in runs[0].items() if isinstance(v, float) and k != "train_min"]:
            values = np.array([r[key] for r in runs], float)
            entry[key] = {"mean": float(values.mean()), "min": float(values.min()), "max": float(values.max())}
        out.append(entry)
    return out


def markdown(summary: list[dict[str, Any]], steps: int, seeds: list[int], samples: int) -> str:
    several = len(seeds) > 1
    lines = ["| variant | " + " | ".join(h for _, h, _ in COLUMNS) + " | training min |", "|---" * (len(COLUMNS) + 2) + "|"]
    for entry in summary:
        cells = []
        for key, _, fmt in COLUMNS:
            v = entry[key]
            cell = fmt.format(v["mean"])
            if several:
                cell += f" ({fmt.format(v['max'] - v['min']).lstrip('+')})"
            cells.append(cell)
        lines.append(f"| {entry['variant']} | " + " | ".join(cells) + f" | {entry['train_min']:.0f} |")
    note = f"mean over seeds {', '.join(map(str, seeds))}; in brackets the spread (max - min)" if several else f"seed {seeds[0]}"
    lines.append(f"\n{steps} training steps per run; {samples} validation samples; {note}; training minutes summed over the seeds.")
    return "\n".join(lines)
