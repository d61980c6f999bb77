"""Section 5: this machine's fp32 matmul peak, FLOPs per stage, achieved GFLOP/s, the profile.

* **Peak**: a large square fp32 matmul (``2 n^3`` FLOPs) through onnxruntime's MatMul
  (the stages' runtime), PyTorch (MKL) and numpy (OpenBLAS, in a subprocess so that
  ``OPENBLAS_NUM_THREADS`` applies), each with the run's thread count; the best of
  them is the measured peak.
* **FLOPs**: ``bench/flops.py`` on each exported graph, batch axis fixed to 1
  (the project-mode bev stage runs T frames per new frame: T times its count).
* **Achieved**: FLOPs / the stage's onnxruntime median from section 1.
* **Profile**: ``SessionOptions.enable_profiling`` over a few runs of each stage;
  kernel time per (optimised-graph) op type, and the convolution kernels' own rate.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from resworld_runtime.manifest import GRAPH_NAMES

from bench.report import fmt, fmt_ms, fmt_x
from bench.timing import Timing, rate_ci, ratio
from bench.workload import stage_feeds

CONV_KERNELS = ("Conv", "FusedConv", "NchwcConv", "QLinearConv", "ConvInteger", "ConvTranspose")
MATMUL_KERNELS = ("MatMul", "FusedMatMul", "Gemm", "MatMulInteger", "QLinearMatMul", "DynamicQuantizeMatMul")


# --------------------------------------------------------------------------- peak


def _ort_matmul(n: int, threads: int, repeats: int, measure) -> Timing:
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])],
        "matmul",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n]), helper.make_tensor_value_info("b", TensorProto.FLOAT, [n, n])],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    session = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {"a": rng.standard_normal((n, n), dtype=np.float32), "b": rng.standard_normal((n, n), dtype=np.float32)}
    del onnx
    return measure(lambda: session.run(None, feeds), repeats)


def _torch_matmul(n: int, repeats: int, measure) -> Timing:
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    out = torch.empty(n, n)
    return measure(lambda: torch.matmul(a, b, out=out), repeats)


_NUMPY_SNIPPET = """
import json, sys, time
import numpy as np
n, repeats = int(sys.argv[1]), int(sys.argv[2])
rng = np.random.default_rng(0)
a = rng.standard_normal((n, n), dtype=np.float32); b = rng.standard_normal((n, n), dtype=np.float32)
a @ b
ms = []
for _ in range(repeats):
    t = time.perf_counter(); a @ b; ms.append((time.perf_counter() - t) * 1e3)
print(json.dumps(ms))
"""


def _numpy_matmul(n: int, threads: int, repeats: int) -> Timing:
    env = dict(os.environ, OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    out = subprocess.run([sys.executable, "-c", _NUMPY_SNIPPET, str(n), str(max(3, repeats))],
                         env=env, capture_output=True, text=True, timeout=600, check=True)
    return Timing.from_samples(json.loads(out.stdout.strip().splitlines()[-1]))


def measure_peak(ctx) -> dict[str, Any]:
    n = 1024 if ctx.smoke else 4096
    repeats = 3 if ctx.smoke else 10
    flop = 2.0 * n**3
    rows = {}
    for name, fn in (
        ("onnxruntime MatMul", lambda: _ort_matmul(n, ctx.threads, repeats, ctx.measure)),
        ("PyTorch matmul (MKL)", lambda: _torch_matmul(n, repeats, ctx.measure)),
        ("numpy matmul (OpenBLAS)", lambda: _numpy_matmul(n, ctx.threads, repeats)),
    ):
        ctx.log(f"peak: {name} {n}x{n}")
        try:
            t = fn()
            # the best sample: the peak is what the hardware can do when nothing interferes
            rows[name] = {"timing": t.to_dict(), "gflops_median": flop / t.median_ms / 1e6, "gflops_best": flop / t.min_ms / 1e6}
        except Exception as exc:  # one library failing must not lose the others
            rows[name] = {"error": f"{type(exc).__name__}: {exc}"}
    ok = {k: v for k, v in rows.items() if "error" not in v}
    # the peak is the best any library reached: on a shared machine the median mostly measures the neighbours
    source = max(ok, key=lambda k: ok[k]["gflops_best"]) if ok else None
    return {"n": n, "threads": ctx.threads, "flop": flop, "rows": rows, "peak_source": source,
            "peak_gflops": ok[source]["gflops_best"] if source else None}


# --------------------------------------------------------------------------- profile


def profile_stage(
    model_dir: Path, manifest, graph: str, feeds: dict[str, np.ndarray], threads: int, runs: int, session_config: dict[str, str]
) -> dict[str, Any]:
    """Kernel time per op type (ms per run) from onnxruntime's own profiler."""
    import onnxruntime as ort

    from resworld_runtime.loader import RuntimeOptions, session_options

    with tempfile.TemporaryDirectory() as tmp:
        so = session_options(RuntimeOptions(intra_op_threads=threads, extra_session_config=session_config), manifest)
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / graph)
        session = ort.InferenceSession(str(model_dir / manifest.graphs[graph].file), so, providers=["CPUExecutionProvider"])
        names = [o.name for o in session.get_outputs()]
        session.run(names, feeds)  # warm-up, dropped below
        for _ in range(runs):
            session.run(names, feeds)
        events = json.loads(Path(session.end_profiling()).read_text())
    runs_seen = [e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"]
    per_op: dict[str, float] = defaultdict(float)
    nodes: dict[str, int] = defaultdict(int)
    # node events of the warm-up run come before the second model_run event ends
    cutoff = runs_seen[0]["ts"] + runs_seen[0]["dur"] if runs_seen else -1
    for e in events:
        if e.get("cat") != "Node" or not str(e.get("name", "")).endswith("_kernel_time") or e["ts"] <= cutoff:
            continue
        op = e.get("args", {}).get("op_name", "?")
        per_op[op] += e["dur"] / 1e3 / runs
        nodes[op] += 1
    run_ms = [e["dur"] / 1e3 for e in runs_seen[1:]]
    total = sum(per_op.values())
    ops = sorted(per_op.items(), key=lambda kv: -kv[1])
    return {
        "runs": runs,
        "run_ms_median": float(np.median(run_ms)) if run_ms else None,
        "kernel_ms": total,
        "ops": [{"op": op, "ms": ms, "share": ms / total if total else None, "nodes": nodes[op] // max(1, runs)} for op, ms in ops],
    }


# --------------------------------------------------------------------------- the section


def run_roofline(ctx) -> dict[str, Any]:
    peak = measure_peak(ctx)
    peak_gflops = peak["peak_gflops"]
    configs: dict[str, Any] = {}
    for config in ctx.configs():
        bm = ctx.model(config)
        runtime = ctx.runtime(bm.name)
        work = ctx.workload(bm.name)
        feeds = stage_feeds(work, runtime.run)
        timings = ctx.stage_timings.get(bm.name, {})
        torch_timings = ctx.torch_stage_timings.get(bm.name, {})
        stages = {}
        for graph in GRAPH_NAMES:
            flops = ctx.flops(bm.name, graph)
            f = feeds[graph]
            batch = int(next(iter(f.values())).shape[0])
            t = timings.get(graph)
            if t is None:
                ctx.log(f"{bm.name} {graph}: timing (section 1 did not run)")
                t = ctx.measure(lambda: runtime.run(graph, **f))
            ctx.log(f"{bm.name} {graph}: profile")
            prof = profile_stage(bm.model_dir, bm.manifest, graph, f, ctx.threads, 2 if ctx.smoke else 5, ctx.ort_config())
            conv_ms = sum(o["ms"] for o in prof["ops"] if o["op"] in CONV_KERNELS)
            mm_ms = sum(o["ms"] for o in prof["ops"] if o["op"] in MATMUL_KERNELS)
            total_flop = flops.total * batch
            conv_flop = (flops.by_op.get("Conv", 0) + flops.by_op.get("ConvTranspose", 0)) * batch
            achieved = total_flop / t.median_ms / 1e6
            t_torch = torch_timings.get(graph)
            torch_gflops = total_flop / t_torch.median_ms / 1e6 if t_torch else None
            stages[graph] = {
                "batch": batch,
                "flops": flops.to_dict(),
                "flop_per_call": total_flop,
                "timing": t.to_dict(),
                "achieved_gflops": achieved,
                "pct_of_peak": 100.0 * achieved / peak_gflops if peak_gflops else None,
                "profile": prof,
                "conv_kernel_ms": conv_ms,
                "matmul_kernel_ms": mm_ms,
                "conv_kernel_gflops": conv_flop / conv_ms / 1e6 if conv_ms else None,
                "conv_kernel_pct_of_peak": (100.0 * conv_flop / conv_ms / 1e6 / peak_gflops) if conv_ms and peak_gflops else None,
                "non_conv_share": 1.0 - conv_ms / prof["kernel_ms"] if prof["kernel_ms"] else None,
                "torch_timing": t_torch.to_dict() if t_torch else None,
                "torch_achieved_gflops": torch_gflops,
                "torch_pct_of_peak": 100.0 * torch_gflops / peak_gflops if torch_gflops and peak_gflops else None,
                # what an fp32 runtime at 100 % of peak could gain over PyTorch eager on this stage
                "fp32_speedup_bound_vs_torch": ratio(peak_gflops, torch_gflops),
            }
        configs[config] = {"model": bm.name, "stages": stages}
    head_cfg = "official" if "official" in configs else "tiny"
    image = configs[head_cfg]["stages"]["image_stage"]
    image_ci = rate_ci(100.0 * image["flop_per_call"] / 1e6 / peak_gflops, image["timing"]) if peak_gflops else None
    headline = {"config": head_cfg, "image_stage_pct_of_peak": image["pct_of_peak"], "peak_gflops": peak_gflops,
                "image_stage_pct_of_peak_ci": image_ci, "image_stage_gflops": image["achieved_gflops"],
                "conv_kernel_pct_of_peak": image["conv_kernel_pct_of_peak"]}
    return {"peak": peak, "configs": configs, "headline": headline, "threads": ctx.threads,
            "tiny_frame": tiny_frame(ctx, configs, peak_gflops)}


def tiny_frame(ctx, configs: dict[str, Any], peak_gflops: float | None) -> dict[str, Any] | None:
    """The served tiny warp frame against the peak: its FLOPs (image + bev + head, one frame) over the
    engine's stateful time from section 2 (``Engine.run_batch``, numpy glue included), else over the
    graphs-only per-frame time of section 1."""
    if not peak_gflops or "tiny" not in configs:
        return None
    stages = configs["tiny"]["stages"]
    flop = sum(s["flop_per_call"] for s in stages.values())  # warp: every stage once per new frame
    row = next((r for r in (ctx.results.get("stateful") or {}).get("rows", [])
                if r["config"] == "tiny" and r["temporal_mode"] == "warp"), None)
    if row is not None:
        timing, source = row["stateful_engine"], "section 2, Engine.run_batch (stateful, batch 1)"
    else:
        per_frame = (ctx.results.get("stages") or {}).get("configs", {}).get("tiny", {}).get("per_frame")
        if not per_frame:
            return None
        timing, source = per_frame["onnxruntime"], "section 1, the three graphs (stateful feeds)"
    scale = 100.0 * flop / 1e6 / peak_gflops  # % of peak = scale / ms
    kernels = {g: s["profile"]["kernel_ms"] for g, s in stages.items()}
    conv = {g: s["conv_kernel_ms"] for g, s in stages.items()}
    return {
        "gflop": flop / 1e9, "timing": timing, "source": source, "peak_gflops": peak_gflops,
        "pct_of_peak": scale / timing["median_ms"], "pct_of_peak_ci": rate_ci(scale, timing),
        # the most the frame could reach if everything but the convolution kernels took no time
        "conv_only_pct_of_peak": scale / sum(conv.values()) if sum(conv.values()) else None,
        "kernel_ms": kernels, "conv_kernel_ms": conv,
        "ms_at_50_pct": flop / 1e6 / (0.5 * peak_gflops),
    }


def markdown_roofline(result: dict[str, Any]) -> list[str]:
    peak = result["peak"]
    lines = [
        f"**Measured fp32 matmul peak** ({peak['n']} x {peak['n']}, {peak['threads']} threads):",
        "",
        "| library | median ms | GFLOP/s (median) | GFLOP/s (best call) |",
        "|---|---|---|---|",
    ]
    for name, r in peak["rows"].items():
        if "error" in r:
            lines.append(f"| {name} | failed: {r['error']} | | |")
        else:
            lines.append(f"| {name} | {fmt_ms(r['timing'])} | {fmt(r['gflops_median'], '.1f')} | {fmt(r['gflops_best'], '.1f')} |")
    lines += ["", f"Peak used below: **{fmt(peak['peak_gflops'], '.1f')} GFLOP/s**, the best call of {peak['peak_source']} "
              "(the best call, because on a shared machine a median also measures the neighbours).", ""]
    lines += [
        "**FLOPs per stage** (Conv, ConvTranspose, MatMul, Gemm, Einsum from the ONNX graph, batch 1, times the batch the "
        "stateful path runs; 1 multiply-add = 2 FLOPs) and the rate each runtime achieves (FLOPs / its median from section 1). "
        "The last column is the most any fp32 runtime could gain over PyTorch eager on that stage: peak / PyTorch's rate.",
        "",
        "| config | stage | batch | GFLOP | onnxruntime GFLOP/s | **% of peak** | conv kernels alone, % of peak | time outside conv kernels | PyTorch GFLOP/s | PyTorch % of peak | fp32 bound vs PyTorch |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for config, c in result["configs"].items():
        for graph, s in c["stages"].items():
            share = s["non_conv_share"]
            lines.append(
                f"| {config} | {graph} | {s['batch']} | {fmt(s['flop_per_call'] / 1e9, '.2f')} | {fmt(s['achieved_gflops'], '.1f')} "
                f"| **{fmt(s['pct_of_peak'], '.1f')}** | {fmt(s['conv_kernel_pct_of_peak'], '.1f')} "
                f"| {fmt(None if share is None else 100 * share, '.0f')} % | {fmt(s.get('torch_achieved_gflops'), '.1f')} "
                f"| {fmt(s.get('torch_pct_of_peak'), '.1f')} | {fmt_x(s.get('fp32_speedup_bound_vs_torch'))} |"
            )
    lines += ["", "FLOPs by op type (GFLOP, batch 1):", "", "| config | stage | by op | nodes with unknown shapes |", "|---|---|---|---|"]
    for config, c in result["configs"].items():
        for graph, s in c["stages"].items():
            by = ", ".join(f"{op} {v / 1e9:.3f}" for op, v in sorted(s["flops"]["by_op"].items(), key=lambda kv: -kv[1]))
            lines.append(f"| {config} | {graph} | {by or '-'} | {len(s['flops']['unknown'])} |")
    lines += ["", "**Profile** (onnxruntime `enable_profiling`, kernel time per op type of the optimised graph, ms per run; top 8):", ""]
    for config, c in result["configs"].items():
        for graph, s in c["stages"].items():
            p = s["profile"]
            top = p["ops"][:8]
            lines.append(f"- {config} `{graph}` ({fmt(p['kernel_ms'], '.2f')} ms in kernels per run): "
                         + ", ".join(f"{o['op']} {o['ms']:.2f} ({100 * o['share']:.0f} %, {o['nodes']} nodes)" for o in top))
    lines += ["", bound_text(result)]
    frame = result.get("tiny_frame")
    if frame:
        ci = frame.get("pct_of_peak_ci")
        conv = frame["conv_kernel_ms"]
        lines += ["", f"**Served tiny frame**: {frame['gflop']:.2f} GFLOP in {frame['timing']['median_ms']:.2f} ms "
                  f"({frame['source']}) = **{frame['pct_of_peak']:.1f} % of peak**"
                  + (f" (95 % interval {ci[0]:.1f} to {ci[1]:.1f})" if ci else "")
                  + f"; 50 % needs {frame['ms_at_50_pct']:.1f} ms. Its convolution kernels alone take "
                  f"{sum(conv.values()):.2f} ms ({', '.join(f'{g} {v:.2f}' for g, v in conv.items())}): with every other op "
                  f"free the frame would reach {fmt(frame['conv_only_pct_of_peak'], '.0f')} % of peak, so the rest of the "
                  "profile above (the head's hundreds of small ops, the bev stage's GridSample) is what stands between the "
                  "frame and the target."]
    return lines


def bound_text(result: dict[str, Any]) -> str:
    """What the numbers say bounds the image stage, written from the measurements."""
    h = result["headline"]
    pct = h.get("image_stage_pct_of_peak")
    if pct is None:
        return ""
    image = result["configs"][h["config"]]["stages"]["image_stage"]
    verdict = "meets" if pct >= 70 else "misses"
    text = f"The image stage ({h['config']}) runs at {pct:.1f} % of the measured peak and {verdict} the 70 % target. "
    conv = image.get("conv_kernel_pct_of_peak")
    if conv is not None:
        outside = [o for o in image["profile"]["ops"] if o["op"] not in CONV_KERNELS][:4]
        share = image["non_conv_share"] or 0.0
        text += (f"Its convolution kernels alone run at {conv:.1f} % of peak; {100 * share:.0f} % of its kernel time is "
                 "outside them (" + ", ".join(f"{o['op']} {100 * o['share']:.0f} %" for o in outside) + "), "
                 "in ops that do no counted FLOPs. ")
    bound = image.get("fp32_speedup_bound_vs_torch")
    if bound is not None:
        text += (f"PyTorch eager reaches {fmt(image.get('torch_pct_of_peak'), '.0f')} % of peak on the same stage, so no fp32 "
                 f"runtime can be more than {bound:.2f}x faster than it there: the 2.5x target of section 1 is out of reach "
                 "in fp32 wherever PyTorch already runs above 40 % of peak; int8 (section 6) is the way past it.")
    return text
