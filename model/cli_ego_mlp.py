"""``resworld train-ego-mlp``: train the ego-status-only MLP baseline and ship its weights.

The scenes are those of the synthetic dataset ``resworld synth --scenes N --seed S``
(scene i is ``Scene.generate((S, i))``, 40 keyframes, the last 20 % of the scenes are
val), generated without rendering: the MLP trains on the dataset's training split, as
the shipped camera model did (``docs/training.md``: ``--scenes 80 --seed 0``), and is
scored open-loop on its val split against constant velocity and stationary.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import torch

from model.ego_mlp import EgoMLPConfig, TrainConfig, open_loop_rows, save_npz, train_ego_mlp
from resworld_data.ego_status import DATASET_DURATION_S, DATASET_VAL_FRACTION, dataset_scene_seeds, ego_samples


def _hidden(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--hidden takes comma-separated ints, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--hidden sizes must be positive, got {text!r}")
    return sizes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("weights/ego_mlp.npz"), help="weights file to write (.npz)")
    parser.add_argument("--scenes", type=int, default=80, help="scenes of the dataset (train + val), as resworld synth")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed: scene i is Scene.generate((seed, i))")
    parser.add_argument("--val-fraction", type=float, default=DATASET_VAL_FRACTION,
                        help="share of scenes held out (the last ones)")
    parser.add_argument("--steps", type=int, default=TrainConfig.steps)
    parser.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    parser.add_argument("--lr", type=float, default=TrainConfig.lr)
    parser.add_argument("--weight-decay", type=float, default=TrainConfig.weight_decay)
    parser.add_argument("--warmup-steps", type=int, default=TrainConfig.warmup_steps)
    parser.add_argument("--init-seed", type=int, default=TrainConfig.seed, help="seed of the initialisation and the batch order")
    parser.add_argument("--hidden", type=_hidden, default=EgoMLPConfig.hidden, help="hidden layer sizes, e.g. 64,64")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json", type=Path, default=None, help="also write the summary (metadata and tables) here")


def _table(rows: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["| method | style | L2 1s | L2 2s | L2 3s | L2 avg |", "|---|---|---|---|---|---|"]
    for method, styles in rows.items():
        for style in ("vad", "uniad"):
            r = styles[style]
            lines.append(f"| {method} | {style} | {r['1s']:.3f} | {r['2s']:.3f} | {r['3s']:.3f} | {r['avg']:.3f} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(args.threads, 1))
    train_seeds = dataset_scene_seeds(args.seed, args.scenes, "train", args.val_fraction)
    val_seeds = dataset_scene_seeds(args.seed, args.scenes, "val", args.val_fraction)
    if not train_seeds or not val_seeds:
        raise SystemExit(f"--scenes {args.scenes} with --val-fraction {args.val_fraction} leaves no train or no val scene")
    t0 = time.perf_counter()
    train = ego_samples(train_seeds)
    val = ego_samples(val_seeds)
    t_data = time.perf_counter() - t0
    print(f"scenes: {len(train_seeds)} train ({len(train)} samples), {len(val_seeds)} val "
          f"({int(val.full_future.sum())} with a full future); generated in {t_data:.0f} s", flush=True)
    recipe = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                         warmup_steps=args.warmup_steps, seed=args.init_seed)
    cfg = EgoMLPConfig(hidden=args.hidden)
    t1 = time.perf_counter()
    def log(step: int, loss: float) -> None:
        print(f"step {step}/{recipe.steps} | loss {loss:.4f}", flush=True)

    model, losses = train_ego_mlp(train, recipe, cfg, log=log, log_every=max(recipe.steps // 10, 1))
    t_train = time.perf_counter() - t1
    rows = open_loop_rows(model, val)
    meta = {
        "train_config": asdict(recipe),
        "data": {
            "dataset_seed": args.seed, "num_scenes": args.scenes, "val_fraction": args.val_fraction,
            "duration_s": DATASET_DURATION_S, "rate": "keyframe",
            "train_scenes": [list(s) for s in train_seeds], "val_scenes": [list(s) for s in val_seeds],
            "train_samples": len(train), "val_samples": int(val.full_future.sum()),
        },
        "final_loss": losses[-1],
        "val_l2": rows,  # metres, samples with a full 3 s future
    }  # no timings: the same command writes the same bytes
    path = save_npz(model, args.out, meta)
    print(_table(rows))
    print(f"wrote {path} ({path.stat().st_size} bytes); trained in {t_train:.0f} s")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return 0
