"""Section 1b: onnxruntime per frame against the best PyTorch a user would run.

PyTorch's CPU speed depends on settings a user picks once per process: the thread
count (``torch.set_num_threads``), OpenMP's wait policy (``OMP_WAIT_POLICY``:
PASSIVE threads sleep between parallel regions, ACTIVE ones spin; it is read when
torch loads libgomp, so each setting runs in its own child process) and
``torch.compile`` (inductor, C++ kernels built with the system compiler). Each
variant runs in a child that rebuilds the same model and workload (the export
cache, the run's seed) and times the per-frame path of PyTorch and onnxruntime
(the service's settings, unchanged across variants) in alternating rounds; the
ratio of each variant comes with a bootstrap interval over those rounds. The
verdict uses the fastest PyTorch variant; a compile that fails is a row with its
reason, not a crash.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.report import fmt, fmt_ms, fmt_x
from bench.timing import independent_ratio_ci, ratio, ratio_ci

WAIT_POLICIES = ("PASSIVE", "ACTIVE")
COMPILE_MODE = "default"
CHILD_TIMEOUT_S = {"tiny": 900, "official": 1800}  # compiling official's three graphs on 2 cores takes many minutes


def variants(threads: int) -> list[dict[str, Any]]:
    """Eager at 1 and the run's thread count under both wait policies; compile is added after them."""
    counts = sorted({1, threads})
    return [{"threads": n, "wait_policy": w, "compile": False} for n in counts for w in WAIT_POLICIES]


def _label(v: dict[str, Any]) -> str:
    kind = f"torch.compile ({COMPILE_MODE})" if v["compile"] else "eager"
    return f"{kind}, {v['threads']} thread{'s' if v['threads'] > 1 else ''}, OMP_WAIT_POLICY={v['wait_policy']}"


def _child_args(ctx, config: str, variant: dict[str, Any]) -> dict[str, Any]:
    o = ctx.options
    # official per-frame calls take seconds: its rounds are capped by the budget, not the repeats
    return {
        "config": config, "cache_dir": str(o.cache_dir), "seed": o.seed,
        "checkpoint": str(o.tiny_checkpoint) if (config == "tiny" and o.tiny_checkpoint) else None,
        "ort_threads": ctx.threads, "ort_config": ctx.ort_config(), "torch_threads": variant["threads"],
        "compile": variant["compile"], "repeats": o.repeats, "warmup": o.warmup,
        "min_time_s": o.min_time_s, "budget_s": o.budget_s,
    }


def run_variant(ctx, config: str, variant: dict[str, Any]) -> dict[str, Any]:
    """One variant in a child process -> its row (timings, ratio and interval, or the error)."""
    env = dict(os.environ, OMP_WAIT_POLICY=variant["wait_policy"], OMP_NUM_THREADS=str(variant["threads"]))
    args = json.dumps(_child_args(ctx, config, variant))
    row: dict[str, Any] = {"variant": _label(variant), **variant}
    start = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, "-m", "bench.torch_best", "_variant", args], env=env, capture_output=True,
                              text=True, timeout=CHILD_TIMEOUT_S.get(config, 900))
    except subprocess.TimeoutExpired:
        row["error"] = f"did not finish within {CHILD_TIMEOUT_S.get(config, 900)} s"
        return row
    row["wall_s"] = round(time.perf_counter() - start, 1)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
    if done.returncode != 0 or not lines:
        row["error"] = f"exit {done.returncode}: {(done.stderr.strip().splitlines() or ['no output'])[-1][:400]}"
        return row
    row.update(json.loads(lines[-1]))
    return row


def run_torch_best(ctx) -> dict[str, Any]:
    out: dict[str, Any] = {"threads": ctx.threads, "configs": {}}
    for config in ctx.configs():
        ctx.model(config)  # the export the children reuse
        ctx.release_runtimes()  # the children need the memory (official sessions hold GBs)
        rows = []
        for v in variants(ctx.threads):
            ctx.log(f"best PyTorch ({config}): {_label(v)}")
            rows.append(run_variant(ctx, config, v))
        eager = [r for r in rows if "error" not in r]
        best_eager = min(eager, key=lambda r: r["torch"]["median_ms"]) if eager else None
        # compile at the best eager setting: what a user who tuned eager first would compile with
        base = best_eager or {"threads": ctx.threads, "wait_policy": "PASSIVE"}
        v = {"threads": base["threads"], "wait_policy": base["wait_policy"], "compile": True}
        if ctx.smoke:
            # compiling tiny's three graphs alone takes minutes on 2 cores: a smoke run checks the eager path
            rows.append({"variant": _label(v), **v, "error": "not run in a smoke run (compiling takes minutes)"})
        else:
            ctx.log(f"best PyTorch ({config}): {_label(v)}")
            rows.append(run_variant(ctx, config, v))
        out["configs"][config] = verdict(rows)
    return out


def verdict(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Each runtime at its best: the fastest PyTorch row against onnxruntime in the child where it ran
    fastest. Not the best row's own pairing: with OMP_WAIT_POLICY=ACTIVE PyTorch's idle OpenMP threads
    spin on the cores between its calls, so onnxruntime timed beside them is slowed by PyTorch's
    setting, not its own (a service runs one of the two, never both in one process)."""
    ok = [r for r in rows if "error" not in r]
    if not ok:
        return {"rows": rows, "best": None, "ort_best": None, "speedup": None, "speedup_ci": None, "torch_ms": None, "ort_ms": None}
    best = min(ok, key=lambda r: r["torch"]["median_ms"])
    ort = min(ok, key=lambda r: r["onnxruntime"]["median_ms"])
    return {
        "rows": rows,
        "best": best["variant"],
        "ort_best": ort["variant"],
        "speedup": ratio(best["torch"]["median_ms"], ort["onnxruntime"]["median_ms"]),
        "speedup_ci": ratio_ci(best["torch"], best["onnxruntime"]) if ort is best
        else independent_ratio_ci(best["torch"], ort["onnxruntime"]),
        "torch_ms": best["torch"]["median_ms"],
        "ort_ms": ort["onnxruntime"]["median_ms"],
    }


def markdown_torch_best(result: dict[str, Any]) -> list[str]:
    lines = [
        "PyTorch per frame under each setting a user would try, each in its own process (OMP_WAIT_POLICY is read when "
        "torch loads), timed in alternating rounds with onnxruntime at the service's settings "
        f"({result['threads']} threads) in the same process. The interval is a 95 % bootstrap over those rounds; "
        "the verdict (`ort_vs_best_torch_*`) takes each runtime at its best: the fastest PyTorch row against "
        "onnxruntime in the process where it ran fastest (with OMP_WAIT_POLICY=ACTIVE PyTorch's idle threads spin on the "
        "cores between its calls and slow whatever runs beside them; its interval then resamples the two sides apart).",
        "",
        "| config | PyTorch | PyTorch ms | onnxruntime ms | onnxruntime speedup | 95 % interval | rounds | max traj diff m |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for config, c in result["configs"].items():
        for r in c["rows"]:
            if "error" in r:
                lines.append(f"| {config} | {r['variant']} | failed: {r['error']} | | | | | |")
                continue
            ci = r.get("speedup_ci")
            name = f"**{r['variant']}** (best)" if r["variant"] == c["best"] else r["variant"]
            lines.append(
                f"| {config} | {name} | {fmt_ms(r['torch'])} | {fmt_ms(r['onnxruntime'])} | {fmt_x(r['speedup'])} "
                f"| {'-' if not ci else f'{ci[0]:.2f} to {ci[1]:.2f}'} | {r['torch']['repeats']} "
                f"| {fmt(r.get('max_abs_trajectory_diff_m'), '.2g')} |"
            )
    lines.append("")
    for config, c in result["configs"].items():
        if c.get("best") is None:
            lines.append(f"- {config}: no PyTorch variant finished, no verdict.")
            continue
        ci = c.get("speedup_ci")
        lines.append(
            f"- {config}: PyTorch at its best ({c['best']}) {c['torch_ms']:.1f} ms against onnxruntime at its best "
            f"({c.get('ort_ms') or 0:.1f} ms, beside {c.get('ort_best')}): **{fmt_x(c['speedup'])}**"
            + (f" (95 % interval {ci[0]:.2f} to {ci[1]:.2f})" if ci else "")
        )
    return lines


# --------------------------------------------------------------------------- the child


def _child(args: dict[str, Any]) -> dict[str, Any]:
    import torch

    from bench.models import ort_runtime, prepare_model, torch_runner
    from bench.suite import BenchContext, BenchOptions
    from bench.workload import build_workload, stateful_step
    from model.config import get_config

    torch.set_num_threads(int(args["torch_threads"]))
    checkpoint = Path(args["checkpoint"]) if args["checkpoint"] else None
    cfg = get_config(args["config"])
    if checkpoint is not None:
        from model.checkpoint import read_checkpoint

        cfg = read_checkpoint(checkpoint)[0]
    name = "official" if args["config"] == "official" else f"{args['config']}-{cfg.flags.temporal_mode}"
    bm = prepare_model(cfg, Path(args["cache_dir"]), name, int(args["seed"]), checkpoint, log=lambda line: None)
    runtime = ort_runtime(bm.model_dir, int(args["ort_threads"]), "all", dict(args["ort_config"]))
    work = build_workload(bm.cfg, runtime.run, int(args["seed"]))
    torch_run = torch_runner(bm, compile_mode=COMPILE_MODE if args["compile"] else None)
    compile_s = None
    if args["compile"]:
        start = time.perf_counter()
        stateful_step(torch_run, work)  # compiles all three graphs
        compile_s = time.perf_counter() - start
    options = BenchOptions(repeats=int(args["repeats"]), warmup=int(args["warmup"]), min_time_s=float(args["min_time_s"]),
                           budget_s=float(args["budget_s"]), threads=int(args["ort_threads"]))
    timed = BenchContext(options, log=lambda line: None).measure_side_by_side(
        {"onnxruntime": lambda: stateful_step(runtime.run, work), "torch": lambda: stateful_step(torch_run, work)})
    a, b = stateful_step(runtime.run, work), stateful_step(torch_run, work)
    diff = max(float(np.abs(a[k].astype(np.float64) - b[k]).max()) for k in a if k in b)
    t_ort, t_torch = timed["onnxruntime"], timed["torch"]
    return {
        "onnxruntime": t_ort.to_dict(), "torch": t_torch.to_dict(),
        "speedup": ratio(t_torch.median_ms, t_ort.median_ms), "speedup_ci": ratio_ci(t_torch, t_ort),
        "max_abs_trajectory_diff_m": diff, "compile_s": compile_s,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "torch_threads": torch.get_num_threads(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="one best-PyTorch variant (run by the benchmark, not by hand)")
    parser.add_argument("command", choices=["_variant"])
    parser.add_argument("args", help="the variant as JSON")
    ns = parser.parse_args(argv)
    print(json.dumps(_child(json.loads(ns.args))), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
