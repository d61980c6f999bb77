"""Section 1, onnxruntime vs PyTorch eager per stage and per frame; section 5b, session settings.

Both runtimes see the same inputs (the stateful per-frame feeds of one k + 1 frame
sample, ``bench/workload.py``) and the same thread count
(``torch.set_num_threads`` = onnxruntime ``intra_op_num_threads``). PyTorch runs
the exporter's own stage wrappers under ``torch.inference_mode``; onnxruntime runs
the exported graphs through ``resworld_runtime.loader`` as the service does. "Per frame" is
the service's work for one new frame with its history cached.
"""

from __future__ import annotations

import gc
from typing import Any

import numpy as np

from resworld_runtime.manifest import GRAPH_NAMES

from bench.models import ort_runtime, torch_runner
from bench.report import fmt, fmt_ms, fmt_x
from bench.timing import ratio
from bench.workload import stage_feeds, stateful_step


def _max_diff(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    return max(float(np.abs(a[k].astype(np.float64) - b[k]).max()) for k in a if k in b)


def run_stages(ctx) -> dict[str, Any]:
    out: dict[str, Any] = {"threads": ctx.threads, "configs": {}}
    for config in ctx.configs():
        bm = ctx.model(config)
        ort_run = ctx.runtime(bm.name).run
        torch_run = torch_runner(bm)
        work = ctx.workload(bm.name)
        feeds = stage_feeds(work, ort_run)
        rows = []
        ctx.stage_timings[bm.name], ctx.torch_stage_timings[bm.name] = {}, {}
        for graph in GRAPH_NAMES:
            f = feeds[graph]
            batch = int(next(iter(f.values())).shape[0])
            ctx.log(f"{bm.name} {graph}: onnxruntime vs PyTorch (batch {batch})")
            timed = ctx.measure_side_by_side({"ort": lambda: ort_run(graph, **f), "torch": lambda: torch_run(graph, **f)})
            t_ort, t_torch = timed["ort"], timed["torch"]
            ctx.stage_timings[bm.name][graph], ctx.torch_stage_timings[bm.name][graph] = t_ort, t_torch
            rows.append({
                "stage": graph,
                "batch": batch,
                "onnxruntime": t_ort.to_dict(),
                "torch": t_torch.to_dict(),
                "speedup": ratio(t_torch.median_ms, t_ort.median_ms),
                "max_abs_diff": _max_diff(ort_run(graph, **f), torch_run(graph, **f)),
            })
        ctx.log(f"{bm.name} per frame ({work.mode})")
        timed = ctx.measure_side_by_side({"ort": lambda: stateful_step(ort_run, work), "torch": lambda: stateful_step(torch_run, work)})
        t_ort, t_torch = timed["ort"], timed["torch"]
        traj = _max_diff(stateful_step(ort_run, work), stateful_step(torch_run, work))
        out["configs"][config] = {
            "model": bm.name,
            "temporal_mode": work.mode,
            "stages": rows,
            "per_frame": {
                "onnxruntime": t_ort.to_dict(),
                "torch": t_torch.to_dict(),
                "speedup": ratio(t_torch.median_ms, t_ort.median_ms),
                "max_abs_trajectory_diff_m": traj,
            },
        }
        if ctx.threads > 1 and config == "tiny":
            out["configs"][config]["per_frame_1_thread"] = _one_thread(ctx, bm, work)
    return out


def _one_thread(ctx, bm, work) -> dict[str, Any]:
    """The per-frame comparison again with one thread each: no thread pool, so no spin or barrier effects."""
    import torch

    ctx.log(f"{bm.name} per frame, 1 thread each")
    runtime = ctx.runtime(bm.name, threads=1)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch_run = torch_runner(bm)
        timed = ctx.measure_side_by_side(
            {"ort": lambda: stateful_step(runtime.run, work), "torch": lambda: stateful_step(torch_run, work)}
        )
    finally:
        torch.set_num_threads(previous)
    t_ort, t_torch = timed["ort"], timed["torch"]
    return {"onnxruntime": t_ort.to_dict(), "torch": t_torch.to_dict(), "speedup": ratio(t_torch.median_ms, t_ort.median_ms)}


def markdown_stages(result: dict[str, Any]) -> list[str]:
    lines = [
        f"Same inputs, same threads ({result['threads']}) for both; PyTorch under `inference_mode`, onnxruntime "
        "with `graph_optimization=all` as the service loads it. Per frame = the service's work for one new frame "
        "with its history cached (warp: image + bev + head; project: image + bev for k + 1 frames + head).",
        "",
        "| config | stage | batch | onnxruntime ms | PyTorch ms | speedup | max abs diff |",
        "|---|---|---|---|---|---|---|",
    ]
    for config, c in result["configs"].items():
        for r in c["stages"]:
            lines.append(
                f"| {config} | {r['stage']} | {r['batch']} | {fmt_ms(r['onnxruntime'])} | {fmt_ms(r['torch'])} "
                f"| {fmt_x(r['speedup'])} | {fmt(r['max_abs_diff'], '.2g')} |"
            )
        p = c["per_frame"]
        lines.append(
            f"| {config} | **per frame** ({c['temporal_mode']}) | 1 | **{fmt_ms(p['onnxruntime'])}** | **{fmt_ms(p['torch'])}** "
            f"| **{fmt_x(p['speedup'])}** | {fmt(p['max_abs_trajectory_diff_m'], '.2g')} m |"
        )
        one = c.get("per_frame_1_thread")
        if one:
            lines.append(f"| {config} | per frame, 1 thread each | 1 | {fmt_ms(one['onnxruntime'])} | {fmt_ms(one['torch'])} "
                         f"| {fmt_x(one['speedup'])} | |")
    lines.append("")
    lines.append("Times are medians of calls taken in alternating rounds (onnxruntime, PyTorch, ...; spread and count in "
                 "the JSON); max abs diff is onnxruntime vs PyTorch on the stage's output.")
    return lines


# --------------------------------------------------------------------------- 5b: session settings

# name -> (graph optimisation level, threads (None = the run's), session config entries)
VARIANTS: dict[str, tuple[str, int | None, tuple[tuple[str, str], ...]]] = {
    "all (service default: no spinning)": ("all", None, ()),
    "extended": ("extended", None, ()),
    "basic": ("basic", None, ()),
    "disable": ("disable", None, ()),
    "all, 1 thread": ("all", 1, ()),
    "all, spinning": ("all", None, (("session.intra_op.allow_spinning", "1"),)),
    "all, denormals as zero": ("all", None, (("session.set_denormal_as_zero", "1"),)),
}


def run_tuning(ctx) -> dict[str, Any]:
    """onnxruntime settings on the per-frame path of the tiny model (and official's image stage)."""
    out: dict[str, Any] = {"threads": ctx.threads, "rows": []}
    targets = [("tiny", "per frame")] + ([] if ctx.smoke else [("official", "image_stage")])
    for config, what in targets:
        bm = ctx.model(config)
        work = ctx.workload(bm.name)
        base = None
        for variant, (level, threads, extra) in VARIANTS.items():
            if threads is not None and threads == ctx.threads and variant != "all (service default)":
                continue  # same as the default on a 1-thread run
            # built, measured and dropped one at a time: official sessions hold hundreds of MB each
            graphs = GRAPH_NAMES if what == "per frame" else ("image_stage",)
            files = {g: bm.model_dir / bm.manifest.graphs[g].file for g in graphs}
            runtime = ort_runtime(bm.model_dir, threads or ctx.threads, level, ctx.ort_config(dict(extra)), files)
            if what == "per frame":
                fn = lambda: stateful_step(runtime.run, work)  # noqa: E731
            else:
                feeds = work.image_feeds(0)
                fn = lambda: runtime.run("image_stage", **feeds)  # noqa: E731
            ctx.log(f"{bm.name} {what}: {variant}")
            t = ctx.measure(fn)
            del runtime, fn
            gc.collect()
            base = base or t.median_ms
            out["rows"].append({
                "config": config, "what": what, "variant": variant, "graph_optimization": level,
                "threads": threads or ctx.threads, "session_config": dict(extra),
                "timing": t.to_dict(), "vs_default": ratio(base, t.median_ms),
            })
    return out


def markdown_tuning(result: dict[str, Any]) -> list[str]:
    lines = [
        "onnxruntime session settings on the same inputs (vs default > 1: faster than the service's default).",
        "",
        "| config | what | variant | threads | ms | vs default |",
        "|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(f"| {r['config']} | {r['what']} | {r['variant']} | {r['threads']} | {fmt_ms(r['timing'])} | {fmt_x(r['vs_default'])} |")
    return lines
