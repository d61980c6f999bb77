"""Section 2: the service's cached per-frame cost vs recomputing all k + 1 frames.

Stateful = ``service.engine.Engine.run_batch`` on one new frame whose k history
slots hold the :class:`service.engine.CachedFrame` s the engine itself produced for
the previous frames (the real service path, its numpy glue included). Stateless =
``resworld_runtime.offline.plan_offline`` on the same k + 1 frames (what the released code
does at test time). Same onnxruntime sessions, same threads, the three timed in
alternating rounds. Both configs in both temporal modes (official's released mode
is project; warp is the same network with the BEV warped instead); the headline
ratios are official's where it ran, tiny's beside them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from resworld.geometry import can_bus_row
from service.engine import Engine, FrameInput, PlanJob

from bench.report import fmt_ms, fmt_x
from bench.timing import ratio
from bench.workload import FrameWorkload, stateful_step, stateless_step


def frame_input(work: FrameWorkload, f: int, timestamp: float) -> FrameInput:
    """Frame ``f`` of the workload's sample as the service's decoded frame."""
    x = work.inputs
    pose = np.asarray(x["ego_to_global"][0, f], dtype=np.float64)
    return FrameInput(
        timestamp=timestamp,
        command=int(x["command"][0]),
        images=np.ascontiguousarray(x["images"][0, f]),
        intrinsics=x["intrinsics"][0, f].astype(np.float64),
        cam_to_ego=x["cam_to_ego"][0, f].astype(np.float64),
        post_rot=x["post_rot"][0, f].astype(np.float64),
        post_tran=x["post_tran"][0, f].astype(np.float64),
        ego_to_global=pose,
        can_bus_row=can_bus_row(pose),
    )


def engine_job(engine: Engine, work: FrameWorkload, spacing_s: float) -> PlanJob:
    """The newest frame with its history slots filled by the engine's own cached frames."""
    t = work.num_frames
    cached = {}
    for f in range(t - 1, 0, -1):  # oldest first, as a stream arrives
        frame = frame_input(work, f, -f * spacing_s)
        cached[f] = engine.run_batch([PlanJob(frame, [None] * (t - 1))])[0].cached
    return PlanJob(frame_input(work, 0, 0.0), [cached[f] for f in range(1, t)])


def _measure_mode(ctx, name: str) -> dict[str, Any]:
    bm = ctx._models[name]
    runtime = ctx.runtime(name)
    work = ctx.workload(name)
    engine = Engine(runtime, max_batch_size=1)
    job = engine_job(engine, work, bm.cfg.history_spacing_s)
    ctx.log(f"{name}: stateful (engine) vs stateless (plan_offline)")
    timed = ctx.measure_side_by_side({
        "stateful": lambda: engine.run_batch([job]),
        "graphs_only": lambda: stateful_step(runtime.run, work),
        "stateless": lambda: stateless_step(runtime.run, work),
    })
    stateful, graphs_only, stateless = timed["stateful"], timed["graphs_only"], timed["stateless"]
    t = work.num_frames
    image, bev, head = (ctx.flops(name, g).total for g in ("image_stage", "bev_stage", "head"))
    flop_stateful = image + (bev if work.mode == "warp" else t * bev) + head
    flop_stateless = t * image + t * bev + head
    calls = {
        "stateful": f"image x1, bev x{1 if work.mode == 'warp' else t} (one batch), head x1",
        "stateless": f"image x{t}, bev x{t} (batched), head x1",
    }
    stages = ctx.stage_timings.get(name)  # section 1's onnxruntime stage times at the stateful feeds, if it ran
    time_bound = None
    if stages:
        i, b, h = (stages[g].median_ms for g in ("image_stage", "bev_stage", "head"))
        # the stateless path as T stateful image (+ bev in warp mode) calls and one head; project: bev is already T frames
        time_bound = ratio(t * i + (t * b if work.mode == "warp" else b) + h, i + b + h)
    return {
        "model": name,
        "config": bm.cfg.name,
        "time_bound": time_bound,
        "head_share": ratio(stages["head"].median_ms, sum(stages[g].median_ms for g in stages)) if stages else None,
        "temporal_mode": work.mode,
        "num_frames": t,
        "stateful_engine": stateful.to_dict(),
        "stateful_graphs_only": graphs_only.to_dict(),
        "stateless": stateless.to_dict(),
        "speedup": ratio(stateless.median_ms, stateful.median_ms),
        "gflop_stateful": flop_stateful / 1e9,
        "gflop_stateless": flop_stateless / 1e9,
        "flop_bound": ratio(flop_stateless, flop_stateful),
        "engine_glue_ms": stateful.median_ms - graphs_only.median_ms,
        "calls": calls,
    }


def run_stateful(ctx) -> dict[str, Any]:
    rows = []
    models = [("tiny", "warp"), ("tiny", "project")] + ([] if ctx.smoke else [("official", "project"), ("official", "warp")])
    for config, mode in models:
        bm = ctx.model(config, mode)
        ctx.release_runtimes()  # only this model's sessions alive while it is timed
        rows.append(_measure_mode(ctx, bm.name))
    by_config: dict[str, dict[str, float]] = {}
    for r in rows:
        by_config.setdefault(r["config"], {})[r["temporal_mode"]] = r["speedup"]
    # the target's numbers: the released network where it was measured, tiny beside it
    headline_config = "official" if "official" in by_config else "tiny"
    return {"threads": ctx.threads, "rows": rows, "headline": by_config[headline_config],
            "headline_config": headline_config, "by_config": by_config}


def markdown_stateful(result: dict[str, Any]) -> list[str]:
    lines = [
        "Stateful = `Engine.run_batch` with k cached history frames (the service path, numpy glue included); "
        "stateless = `plan_offline` over all k + 1 frames (the released test-time behaviour). onnxruntime, "
        f"{result['threads']} threads.",
        "",
        "| config | mode | stateful ms | (graphs only) | stateless ms | **speedup** | FLOP bound | time bound | GFLOP stateful / stateless | stateful runs | stateless runs |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['config']} | {r['temporal_mode']} | {fmt_ms(r['stateful_engine'])} | {fmt_ms(r['stateful_graphs_only'])} "
            f"| {fmt_ms(r['stateless'])} | **{fmt_x(r['speedup'])}** | {fmt_x(r['flop_bound'])} | {fmt_x(r.get('time_bound'))} "
            f"| {r['gflop_stateful']:.2f} / {r['gflop_stateless']:.2f} | {r['calls']['stateful']} | {r['calls']['stateless']} |"
        )
    lines += [
        "",
        "FLOP bound = stateless / stateful FLOPs (section 5's counts): (T x image + T x bev + head) / (image + bev + head) "
        "in warp mode, (T x image + T x bev + head) / (image + T x bev + head) in project mode, T = k + 1. In project mode "
        "every history frame is re-projected into the current ego frame, so its whole bev stage (view transform and BEV "
        "encoder) runs again on every frame; no exact cache can avoid that, and where the FLOP bound is below 1.8x the "
        "project-mode target cannot be met by caching. Warp mode caches the encoded BEV and pays the bev stage once.",
        "",
        "Time bound = the same ratio from section 1's measured stage times (stateless as T stateful-sized image and bev "
        "calls plus one head; shown where section 1 timed the model's stages). It is lower than the FLOP bound where the "
        "head, which both paths run once, takes more time than its FLOPs say: its many small ops run far below peak "
        "(section 5).",
    ]
    for r in result["rows"]:
        if r.get("head_share") is not None and r["temporal_mode"] == "warp":
            lines.append("")
            lines.append(f"{r['config']} ({r['temporal_mode']}): the head is {100 * r['head_share']:.0f} % of a stateful frame's "
                         f"graph time and the stateless path runs it once too, so at these stage times caching gains at most "
                         f"{fmt_x(r['time_bound'])}.")
    return lines
