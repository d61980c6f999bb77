"""``resworld ablation``: the paper's Table 3 switches trained side by side on one dataset.

    resworld ablation --data data/synth-tiny-train --out runs/ablation --steps 300 --seeds 0,1
    resworld ablation --data data/synth-tiny-train --out runs/ablation-gpu --device cuda --jobs 10 \\
        --results docs/ablation/gpu-long --seeds 0,1

Loads the samples once, trains each variant with the same recipe (``resworld
train``'s recipe flags) for each seed, evaluates each EMA model on the validation
split and writes ``ablation.json`` (one row per run, and per variant the mean and
spread over the seeds) and ``ablation.md``. Variants: ``baseline`` (no TR-World,
no FGTR), ``tr-world``, ``fgtr``, ``full``, and ``full+future`` (future
supervision on B_future). Run ``<variant>-s<seed>`` resumes like ``resworld train
--out`` (``--fresh`` starts them over): a long ablation continues where it stopped
when the same command is run again, and runs already complete are only evaluated.
``--eval-every`` writes each run's validation curve (final and prior trajectory).

``--jobs N`` runs up to N (variant, seed) runs at once, each as its own process
(this command for that one run, with ``--no-table``; its output in
``<run>/ablation.log``, its progress lines printed here too) with ``--threads`` torch threads (default: the cores
shared out); a run that fails is reported with the end of its log and the others
go on; the table is the one the runs give one after another. ``--device cuda``
puts every run on the GPU (all jobs share it). ``--results DIR`` keeps what is
worth committing apart from the checkpoints: per run ``<run>.json`` (the command
that reproduces it, recipe, model config, steps, wall time, device, its table row
and the whole evaluation) and the table as ``ablation.json`` and ``ablation.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.cli_train import VARIANTS, add_device_argument, add_loss_arguments, add_recipe_arguments, recipe_from, with_loss_arguments
from model.config import CONFIGS, get_config
from model.train import DeviceUnavailableError, ResumeMismatchError, Trainer, device_planner, machine_description, resolve_device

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
RUN_RECORD = "ablation_run.json"  # in each run directory: what --results keeps of the run
RUN_LOG = "ablation.log"  # in each run directory: a --jobs run's output
LOG_TAIL_LINES = 20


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
    add_device_argument(parser)
    parser.add_argument("--jobs", type=int, default=1,
                        help="runs at once, each its own process (default 1: one after another in this process); "
                             "each gets --threads torch threads, by default the CPU cores divided by the jobs")
    parser.add_argument("--results", default=None,
                        help="also write each run's JSON and the table here (small files to commit; checkpoints stay in --out)")
    parser.add_argument("--no-table", action="store_true", help="write each run's JSON but no table (how --jobs runs each run)")


def parse_list(text: str, what: str, allowed: tuple[str, ...] | None = None) -> list[str]:
    items = [v.strip() for v in text.split(",") if v.strip()]
    if not items:
        raise SystemExit(f"resworld ablation: --{what} names nothing")
    unknown = [v for v in items if allowed is not None and v not in allowed]
    if unknown:
        raise SystemExit(f"resworld ablation: unknown {what} {unknown}; choose from {allowed}")
    return items


@dataclass(frozen=True)
class RunSpec:
    """One run of the ablation: a variant trained with one seed."""

    variant: str
    seed: int

    @property
    def name(self) -> str:
        """Its directory under ``--out`` and its file stem under ``--results``."""
        return f"{self.variant.replace('+', '-')}-s{self.seed}"

    @property
    def tag(self) -> str:
        return f"{self.variant}/s{self.seed}"


@dataclass
class RunFailure:
    """A run that did not finish: its exit status and the end of its log."""

    spec: RunSpec
    returncode: int
    log: str
    log_tail: list[str]


def command_for(args: argparse.Namespace, **changes: Any) -> list[str]:
    """``resworld ablation`` arguments that ask for what ``args`` holds, with ``changes`` (by dest)."""
    parser = argparse.ArgumentParser(add_help=False)
    add_arguments(parser)
    values = {**vars(args), **changes}
    argv: list[str] = []
    for action in parser._actions:
        if not action.option_strings or action.dest not in values:
            continue
        value, flag = values[action.dest], action.option_strings[0]
        if value is None or (value == action.default and not action.required):
            continue
        if isinstance(action, argparse.BooleanOptionalAction):
            argv.append(flag if value else "--no-" + flag[2:])
        elif action.nargs == 0:  # store_true
            argv.append(flag)
        else:
            argv += [flag, str(value)]
    return argv


def run(args: argparse.Namespace) -> int:
    variants = parse_list(args.variants, "variants", ALL)
    try:
        seeds = [int(v) for v in parse_list(args.seeds, "seeds")]
    except ValueError:
        raise SystemExit(f"resworld ablation: --seeds takes comma-separated integers, not {args.seeds!r}") from None
    if args.jobs < 1:
        raise SystemExit(f"resworld ablation: --jobs must be at least 1, not {args.jobs}")
    try:
        device = resolve_device(args.device)
    except DeviceUnavailableError as exc:
        print(f"resworld ablation: {exc}", file=sys.stderr)
        return 2
    specs = [RunSpec(name, seed) for name in variants for seed in seeds]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.jobs > 1 and len(specs) > 1:
        records, failures = run_jobs(args, specs)
    else:
        try:
            records, failures = run_here(args, specs, device), []
        except ResumeMismatchError as exc:
            print(f"resworld ablation: {exc}", file=sys.stderr)
            return 2
    if records and not args.no_table:
        write_table(args, seeds, records, failures)
    for failure in failures:
        print(f"resworld ablation: run {failure.spec.tag} failed (exit {failure.returncode}); its log: {failure.log}", file=sys.stderr)
    return 1 if failures else 0


def run_here(args: argparse.Namespace, specs: Sequence[RunSpec], device: torch.device) -> list[dict[str, Any]]:
    """Train and evaluate the runs one after another in this process; their records."""
    from resworld_data.world import SynthDataset
    from resworld_data.samples import SampleTable
    from model.evaluate import evaluate

    base = get_config(args.config).replace(flags__ego_status=args.ego_status, flags__residual_refinement=args.residual_refinement)
    base = with_loss_arguments(base, args)
    dataset = SynthDataset(args.data)
    train = SampleTable(dataset, "train", base.num_frames - 1, wrap_yaw=base.can_bus_wrap_yaw, can_bus_rotation=base.can_bus_rotation)
    val = SampleTable(dataset, "val", base.num_frames - 1, require_future=True, wrap_yaw=base.can_bus_wrap_yaw, can_bus_rotation=base.can_bus_rotation)
    out = Path(args.out)
    records = []
    for spec in specs:
        begin = time.perf_counter()
        cfg = base.replace(**VARIANTS[spec.variant.split("+")[0]], flags__future_supervision=spec.variant.endswith("+future"))
        tc = recipe_from(args, seed=spec.seed)
        trainer = Trainer(cfg, tc, train, out / spec.name, val_samples=val if tc.eval_every else None, fresh=args.fresh,
                          log=lambda line, t=spec.tag: print(f"[{t}] {line}", flush=True), device=device)
        model = trainer.run(progress=not args.no_progress)
        result = evaluate(device_planner(model, device), val)
        row = {"variant": spec.variant, "seed": spec.seed, "train_min": round(trainer.state.train_seconds / 60, 1),
               **result_columns(result)}
        print(json.dumps(row), flush=True)
        record = {
            "variant": spec.variant,
            "seed": spec.seed,
            # this run alone, resumed or repeated
            "command": "resworld ablation " + shlex.join(command_for(args, variants=spec.variant, seeds=str(spec.seed), jobs=1)),
            "steps": tc.steps,
            "batch_size": tc.batch_size,
            "recipe": asdict(tc),
            "model_config": cfg.to_dict(),
            "device": str(device),
            "machine": machine_description(device),
            "wall_s": round(time.perf_counter() - begin, 1),  # this invocation: training (or resuming) and evaluation
            "train_seconds": round(trainer.state.train_seconds, 1),  # every invocation's training together
            "steps_per_s": round(tc.steps / trainer.state.train_seconds, 3) if trainer.state.train_seconds > 0 else None,
            "resumed_from_step": trainer.resumed_from,
            "row": row,
            "evaluation": result,
        }
        write_json(out / spec.name / RUN_RECORD, record)
        if args.results:
            write_json(Path(args.results) / f"{spec.name}.json", record)
        records.append(record)
    return records


def run_jobs(args: argparse.Namespace, specs: Sequence[RunSpec]) -> tuple[list[dict[str, Any]], list[RunFailure]]:
    """Up to ``--jobs`` runs at once, one process each; the records in ``specs`` order and the failures."""
    jobs = min(args.jobs, len(specs))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = args.tc_threads or max(1, cores // jobs)
    print(f"resworld ablation: {len(specs)} runs, {jobs} at a time, {threads} torch thread(s) each, on {args.device}", flush=True)
    done: dict[RunSpec, dict[str, Any]] = {}
    failures: list[RunFailure] = []
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        pending = {pool.submit(run_job, args, spec, threads): spec for spec in specs}
        for future in as_completed(pending):
            spec, outcome = pending[future], future.result()
            if isinstance(outcome, RunFailure):
                failures.append(outcome)
                tail = "\n".join(f"    {line}" for line in outcome.log_tail)
                print(f"[{spec.tag}] FAILED (exit {outcome.returncode}); the end of {outcome.log}:\n{tail}", flush=True)
            else:
                done[spec] = outcome
                print(f"[{spec.tag}] done in {outcome['wall_s']:.0f} s: {json.dumps(outcome['row'])}", flush=True)
    return [done[s] for s in specs if s in done], [f for s in specs for f in failures if f.spec == s]


def run_job(args: argparse.Namespace, spec: RunSpec, threads: int) -> dict[str, Any] | RunFailure:
    """One run as its own ``resworld ablation`` process, output into its run directory's log."""
    argv = command_for(args, variants=spec.variant, seeds=str(spec.seed), jobs=1, tc_threads=threads, no_table=True)
    run_dir = Path(args.out) / spec.name
    run_dir.mkdir(parents=True, exist_ok=True)
    log = run_dir / RUN_LOG
    # every library's own thread pool sized to the job's share of the cores
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"}
    with open(log, "a") as handle:
        handle.write(f"$ resworld ablation {shlex.join(argv)}\n")
        with subprocess.Popen([sys.executable, "-m", "resworld_cli", "ablation", *argv], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, text=True, errors="replace") as child:
            for line in child.stdout:  # into the log, and its progress lines here as the sequential runs print them
                handle.write(line)
                handle.flush()
                if line.startswith(f"[{spec.tag}] ") and not args.no_progress:
                    print(line, end="", flush=True)
        code = child.returncode
    if code != 0:
        lines = log.read_text(errors="replace").splitlines()
        return RunFailure(spec, code, str(log), lines[-LOG_TAIL_LINES:])
    return json.loads((run_dir / RUN_RECORD).read_text())


def write_json(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=2) + "\n")


def write_table(args: argparse.Namespace, seeds: list[int], records: list[dict[str, Any]], failures: list[RunFailure]) -> None:
    """``ablation.json`` and ``ablation.md`` into ``--out`` (and ``--results``), printed too."""
    rows = [r["row"] for r in records]
    steps = recipe_from(args).steps
    summary = summarise(rows)
    table = {
        "steps": steps, "seeds": seeds, "rows": rows, "variants": summary,
        "command": "resworld ablation " + shlex.join(command_for(args)),
        "device": str(args.device),
        "wall_s": {r["variant"] + "/s" + str(r["seed"]): r["wall_s"] for r in records},
        "failed": [{"variant": f.spec.variant, "seed": f.spec.seed, "returncode": f.returncode, "log_tail": f.log_tail}
                   for f in failures],
    }
    text = markdown(summary, steps, seeds, rows[0]["samples"])
    if failures:
        text += "\n\nFailed, not in the table: " + ", ".join(f"{f.spec.tag} (exit {f.returncode})" for f in failures) + "."
    for folder in [Path(args.out)] + ([Path(args.results)] if args.results else []):
        write_json(folder / "ablation.json", table)
        (folder / "ablation.md").write_text(text + "\n")
    print(text)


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
