"""Section 6: fp32 vs int8 (static QDQ), fp16 and bf16: latency and what accuracy it costs.

* **Data**: a small synthetic dataset at the model's input size
  (``resworld_data.world.write_dataset``, cached); its ``train`` scenes calibrate, its
  ``val`` scenes are held out for accuracy.
* **int8**: ``onnxruntime.quantization.quantize_static``, QDQ format, per-channel
  int8 weights, uint8 activations, MinMax ranges from the calibration frames'
  real stage inputs (recorded while the fp32 graphs plan the training samples).
  Only convolutions are quantised: the bev stage's MatMuls project BEV points into
  the cameras (metres and pixels), and at int8 they move the trained tiny model's
  waypoints by up to 1.6 m (Conv only: 0.2 m); the head's attention MatMuls add
  0.3 m more. Variants (``INT8_VARIANTS``): image + bev stages (head fp32: the
  attention and the deformable sampling, little compute), all three graphs, the
  image stage alone, and all three in QOperator format (QLinearConv nodes; tiny
  only). The variant that serves (``choose_int8``) is the fastest whose open-loop
  L2 moved by at most 2 % with the collision rate not higher; it and the headline
  variant are then timed against fp32 in alternating rounds for the speedups'
  bootstrap intervals.
* **fp16**: ``onnxruntime.transformers.float16`` conversion with float32 I/O, on
  the CPU execution provider; **bf16**: PyTorch CPU autocast (oneDNN, AVX-512 BF16 /
  AMX), only where the CPU reports those flags. What the CPU or runtime does not
  support is said in the table, not skipped silently.
* **Accuracy**: per variant, the max difference of the cumulative waypoints (all
  command modes, metres) against onnxruntime fp32 on the held-out samples, and the
  change of the open-loop metrics (``model.evaluate``: L2 and collision rate).
"""

from __future__ import annotations

import gc
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from resworld_runtime.manifest import GRAPH_NAMES
from resworld_runtime.offline import plan_offline
from export.quantize import Recipe, quantize_in_subprocess, record_feeds, render_dataset

from bench.machine import cpu_flags
from bench.models import RunGraph, ort_runtime, torch_runner
from bench.report import fmt, fmt_ms, fmt_x
from bench.timing import measure, ratio, ratio_ci
from bench.workload import stateful_step

# recipe tag -> the recipe; every tag's graphs are quantised once (all three) and cached
RECIPES: dict[str, Recipe] = {"qdq": Recipe(), "qoperator": Recipe(quant_format="qoperator")}
# label -> (recipe tag, the graphs that use its int8 copy); tiny tries every variant, official the QDQ ones
INT8_VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "int8 (image + bev)": ("qdq", ("image_stage", "bev_stage")),
    "int8 (all graphs)": ("qdq", GRAPH_NAMES),
    "int8 (image only)": ("qdq", ("image_stage",)),
    "int8 QOperator (all graphs)": ("qoperator", GRAPH_NAMES),
}
OFFICIAL_INT8 = ("int8 (image + bev)", "int8 (all graphs)")  # official's calibration runs take minutes per recipe
HEADLINE_INT8 = "int8 (image + bev)"
L2_CHANGE_PCT_MAX = 2.0  # DESIGN section 4: int8 may move the open-loop L2 by at most 2 %
SLOW_FACTOR = 3.0  # a probed variant this much slower than fp32 on one image-stage call is not measured further
PROBED = ("onnxruntime fp16",)  # variants that may lack fast CPU kernels (minutes per official frame)


# --------------------------------------------------------------------------- data


def ensure_dataset(cache_dir: Path, height: int, width: int, scenes: int, frames: int, seed: int, log) -> Path:
    """A cached synthetic dataset (half train for calibration, half val held out)."""
    root = Path(cache_dir) / f"synth-{height}x{width}-s{scenes}-f{frames}-seed{seed}"
    return render_dataset(root, height, width, scenes, frames, seed, log)


# --------------------------------------------------------------------------- quantisation


def ensure_int8(ctx, bm, recorded: dict[str, list[dict[str, np.ndarray]]], calib_id: str, tag: str = "qdq") -> Path:
    """The graphs of ``bm`` quantised by recipe ``tag`` (all three; variants pick which to use), cached."""
    import onnxruntime as ort

    out = _int8_dir(ctx, bm, tag)
    stamp = _int8_stamp(bm, calib_id, ort.__version__, RECIPES[tag])
    if _int8_cached(out, stamp):
        return out
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    for graph in GRAPH_NAMES:
        ctx.log(f"precision: quantising {bm.name} {graph} ({tag}) on {len(recorded[graph])} calibration inputs")
        quantize_in_subprocess(bm.model_dir / bm.manifest.graphs[graph].file, out / f"{graph}.onnx", recorded[graph], RECIPES[tag])
    (out / "quantization.json").write_text(json.dumps(stamp, indent=2) + "\n")
    return out


def _int8_dir(ctx, bm, tag: str) -> Path:
    return Path(ctx.options.cache_dir) / (f"{bm.name}-int8" if tag == "qdq" else f"{bm.name}-int8-{tag}")


def _int8_stamp(bm, calib_id: str, ort_version: str, recipe: Recipe) -> dict[str, Any]:
    return {"model_hash": bm.manifest.model_hash, "calibration": calib_id, "onnxruntime": ort_version,
            "recipe": recipe.to_dict(), "pre_process": False}


def _int8_cached(out: Path, stamp: dict[str, Any]) -> bool:
    path = out / "quantization.json"
    return path.is_file() and json.loads(path.read_text()) == stamp and all((out / f"{g}.onnx").is_file() for g in GRAPH_NAMES)


def _int8_for(ctx, bm, fp32_files: dict[str, Path], config: dict[str, Any], samples, calib_id: str, tags) -> dict[str, Path]:
    """The cached int8 graphs of every recipe in ``tags``; the calibration inputs are recorded once with
    fp32 sessions (then dropped) when any recipe still has to be quantised."""
    import onnxruntime as ort

    out = {tag: _int8_dir(ctx, bm, tag) for tag in tags}
    todo = [t for t in tags if not _int8_cached(out[t], _int8_stamp(bm, calib_id, ort.__version__, RECIPES[t]))]
    if todo:
        ctx.log(f"precision ({bm.name}): recording calibration inputs from {len(samples)} samples")
        fp32 = ort_runtime(bm.model_dir, ctx.threads, "all", ctx.ort_config(), fp32_files)
        recorded = record_feeds(fp32.run, config, samples)
        del fp32
        gc.collect()
        for tag in todo:
            ensure_int8(ctx, bm, recorded, calib_id, tag)
    return out


def ensure_fp16(ctx, bm) -> Path:
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    out = Path(ctx.options.cache_dir) / f"{bm.name}-fp16"
    stamp = {"model_hash": bm.manifest.model_hash, "keep_io_types": True}
    stamp_path = out / "conversion.json"
    if stamp_path.is_file() and json.loads(stamp_path.read_text()) == stamp:
        return out
    out.mkdir(parents=True, exist_ok=True)
    for graph in GRAPH_NAMES:
        model = onnx.load(str(bm.model_dir / bm.manifest.graphs[graph].file))
        onnx.save(convert_float_to_float16(model, keep_io_types=True), str(out / f"{graph}.onnx"))
    stamp_path.write_text(json.dumps(stamp) + "\n")
    return out


# --------------------------------------------------------------------------- accuracy


def _accuracy(run: RunGraph, config: dict[str, Any], samples, batch_size: int) -> tuple[dict[str, Any], np.ndarray]:
    """Metrics of a planner built on ``run`` and its cumulative waypoints (S, modes, steps, 2)."""
    from model.evaluate import evaluate

    predictions: list[np.ndarray] = []

    def planner(batch: dict[str, np.ndarray]) -> np.ndarray:
        final = plan_offline(run, config, **batch)["final_trajectory"]
        predictions.append(np.cumsum(final.astype(np.float64), axis=-2))
        return final

    result = evaluate(planner, samples, batch_size=batch_size)
    waypoints = np.concatenate(predictions) if predictions else np.zeros((0,))
    rows = {f"{r['style']}": r for r in result["rows"] if r["method"] == "model"}
    return {"samples": result["samples"], "rows": rows}, waypoints


def _metric_summary(acc: dict[str, Any], ref: dict[str, Any] | None) -> dict[str, Any]:
    out = {}
    for style, row in acc["rows"].items():
        l2, cr = row["l2"]["avg"], row["collision"]["avg"]
        entry = {"l2_avg_m": l2, "collision_avg_pct": cr}
        if ref is not None and style in ref["rows"]:
            entry["l2_change_m"] = l2 - ref["rows"][style]["l2"]["avg"]
            entry["collision_change_pct"] = cr - ref["rows"][style]["collision"]["avg"]
        out[style] = entry
    return out


# --------------------------------------------------------------------------- the section


def _precision_for(ctx, config: str) -> dict[str, Any]:
    import torch

    from resworld_data.world import SynthDataset
    from resworld_data.samples import SampleTable

    bm = ctx.model(config)
    m = bm.manifest
    k = int(m.num_frames) - 1
    # sizes: official frames cost seconds each, so it gets the smoke-sized data set even in a full run
    small = ctx.smoke or config == "official"
    scenes, frames = (2, 10) if small else (6, 16)
    n_calib = 4 if small else 8
    n_eval = 2 if config == "official" else 4 if ctx.smoke else None  # None: every held-out sample
    root = ensure_dataset(ctx.options.cache_dir, m.image_height, m.image_width, scenes, frames, 11, ctx.log)
    dataset = SynthDataset(root)
    calib = SampleTable(dataset, "train", k)
    held_out = SampleTable(dataset, "val", k, require_future=True)
    calib_samples = [calib[i] for i in np.linspace(0, len(calib) - 1, min(n_calib, len(calib))).astype(int)]
    eval_samples = [held_out[i] for i in range(len(held_out))][:n_eval]

    # one variant's sessions alive at a time: official's hold GBs of arena after a k + 1 frame plan
    work = ctx.workload(bm.name)
    ctx.release_runtimes()
    fp32_files = {g: bm.model_dir / m.graphs[g].file for g in GRAPH_NAMES}
    config_dict = bm.cfg.to_dict()
    int8_labels = [k for k in INT8_VARIANTS if config != "official" or k in OFFICIAL_INT8]
    tags = sorted({INT8_VARIANTS[k][0] for k in int8_labels})
    int8_dirs = _int8_for(ctx, bm, fp32_files, config_dict, calib_samples, f"{root.name}:train:{len(calib_samples)}", tags)

    def make_runtime(files: dict[str, Path]):
        return ort_runtime(bm.model_dir, ctx.threads, "all", ctx.ort_config(), files)

    int8_files: dict[str, dict[str, Path]] = {}
    variants: dict[str, Callable[[], RunGraph]] = {"onnxruntime fp32": lambda: make_runtime(fp32_files).run}
    for label in int8_labels:
        tag, graphs = INT8_VARIANTS[label]
        files = {g: (int8_dirs[tag] / f"{g}.onnx" if g in graphs else fp32_files[g]) for g in GRAPH_NAMES}
        int8_files[label] = files
        variants[label] = lambda files=files: make_runtime(files).run
    variants["onnxruntime fp16"] = lambda: ort_runtime(
        bm.model_dir, ctx.threads, "all", ctx.ort_config(), {g: ensure_fp16(ctx, bm) / f"{g}.onnx" for g in GRAPH_NAMES}).run
    variants["PyTorch fp32"] = lambda: torch_runner(bm)
    flags = cpu_flags()
    bf16_ok = bool({"avx512_bf16", "amx_bf16"} & flags)
    variants["PyTorch bf16 (autocast)"] = (lambda: torch_runner(bm, torch.bfloat16)) if bf16_ok else None

    image_feeds = work.image_feeds(0)
    eval_batch = 1 if config == "official" else 4  # 4 official samples = 72 images in one call
    rows, ref_acc, ref_wp, base = [], None, None, None
    for label, make in variants.items():
        row: dict[str, Any] = {"variant": label}
        if make is None:
            row["unsupported"] = "the CPU reports neither avx512_bf16 nor amx_bf16"
            rows.append(row)
            continue
        try:
            run = make()
            ctx.log(f"precision ({bm.name}): {label}")
            probe = measure(lambda: run("image_stage", **image_feeds), 1, warmup=1) if label in PROBED else None
            if probe is not None and base is not None and probe.median_ms > SLOW_FACTOR * base[1]:
                # no fast kernels for it here: one call says so, the full measurement would take many minutes
                row.update({"image_stage": probe.to_dict(), "image_stage_speedup": ratio(base[1], probe.median_ms),
                            "skipped": f"image stage {probe.median_ms / base[1]:.1f}x slower than fp32 (one call); "
                                       "not a candidate, per-frame and accuracy not measured"})
                rows.append(row)
                continue
            image = ctx.measure(lambda: run("image_stage", **image_feeds))
            per_frame = ctx.measure(lambda: stateful_step(run, work))
            acc, waypoints = _accuracy(run, config_dict, eval_samples, eval_batch)
        except Exception as exc:  # an unsupported precision is a result, not a crash
            row["unsupported"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}"
            rows.append(row)
            continue
        finally:
            run = None  # the variant's sessions (hundreds of MB on official) go before the next one loads
            gc.collect()
        if ref_acc is None:
            ref_acc, ref_wp, base = acc, waypoints, (per_frame.median_ms, image.median_ms)
        row.update({
            "per_frame": per_frame.to_dict(),
            "image_stage": image.to_dict(),
            "per_frame_speedup": ratio(base[0], per_frame.median_ms),
            "image_stage_speedup": ratio(base[1], image.median_ms),
            "max_waypoint_diff_m": float(np.abs(waypoints - ref_wp).max()) if waypoints.shape == ref_wp.shape and waypoints.size else None,
            "metrics": _metric_summary(acc, ref_acc),
            "samples": acc["samples"],
        })
        rows.append(row)
    chosen = choose_int8(rows)
    paired = None
    if chosen is not None:
        # fp32 and the int8 copies timed in alternating rounds: the speedups' intervals come from these
        labels = [chosen] + ([HEADLINE_INT8] if HEADLINE_INT8 != chosen and HEADLINE_INT8 in int8_files else [])
        runs = {"onnxruntime fp32": make_runtime(fp32_files).run}
        runs.update({label: make_runtime(int8_files[label]).run for label in labels})
        ctx.log(f"precision ({bm.name}): fp32 vs {', '.join(labels)} per frame, alternating rounds")
        timed = ctx.measure_side_by_side({label: (lambda run=run: stateful_step(run, work)) for label, run in runs.items()})
        fp32_t = timed.pop("onnxruntime fp32")
        paired = {"fp32": fp32_t.to_dict(), "variants": {
            label: {"timing": t.to_dict(), "speedup": ratio(fp32_t.median_ms, t.median_ms), "speedup_ci": ratio_ci(fp32_t, t)}
            for label, t in timed.items()}}
        del runs
        gc.collect()
    return {
        "model": bm.name,
        "chosen_int8": chosen,
        "paired": paired,
        "dataset": str(root),
        "calibration_samples": len(calib_samples),
        "held_out_samples": len(eval_samples),
        "weights": bm.weights_source,
        "rows": rows,
        "cpu": {f: f in flags for f in ("avx512_vnni", "amx_int8", "avx512_bf16", "amx_bf16", "avx512_fp16")},
    }


def l2_change_pct(row: dict[str, Any]) -> tuple[float | None, float | None]:
    """(VAD-style L2 change in % of fp32's L2, collision change in points) of one variant's row."""
    vad = (row.get("metrics") or {}).get("vad") or next(iter((row.get("metrics") or {}).values()), {})
    l2, change = vad.get("l2_avg_m"), vad.get("l2_change_m")
    if l2 is None or change is None or l2 - change == 0:
        return None, vad.get("collision_change_pct")
    return 100.0 * change / (l2 - change), vad.get("collision_change_pct")


def choose_int8(rows: list[dict[str, Any]]) -> str | None:
    """The fastest int8 variant (per frame) whose L2 moved by at most 2 % and whose collision rate did not
    rise; None when no int8 variant ran. Where none keeps the accuracy, the fastest one is named anyway
    (its accuracy row says what it costs)."""
    int8 = [r for r in rows if r["variant"] in INT8_VARIANTS and r.get("per_frame")]
    if not int8:
        return None

    def keeps_accuracy(r: dict[str, Any]) -> bool:
        pct, collision = l2_change_pct(r)
        return pct is not None and abs(pct) <= L2_CHANGE_PCT_MAX and (collision or 0.0) <= 0.0

    pool = [r for r in int8 if keeps_accuracy(r)] or int8
    return min(pool, key=lambda r: r["per_frame"]["median_ms"])["variant"]


def run_precision(ctx) -> dict[str, Any]:
    configs = {c: _precision_for(ctx, c) for c in ctx.configs()}
    head_cfg = "official" if "official" in configs else "tiny"
    int8 = next((r for r in configs[head_cfg]["rows"] if r["variant"] == HEADLINE_INT8), {})
    accuracy = None
    if int8.get("max_waypoint_diff_m") is not None:
        accuracy = f"max waypoint diff {int8['max_waypoint_diff_m']:.3f} m vs fp32 on {configs[head_cfg]['held_out_samples']} held-out samples"
    paired = (configs[head_cfg].get("paired") or {}).get("variants", {}).get(HEADLINE_INT8) or {}
    headline = {"config": head_cfg, "variant": HEADLINE_INT8, "int8_speedup": paired.get("speedup", int8.get("per_frame_speedup")),
                "int8_speedup_ci": paired.get("speedup_ci"),
                "int8_image_stage_speedup": int8.get("image_stage_speedup"), "accuracy": accuracy}
    return {"configs": configs, "headline": headline, "threads": ctx.threads, "trained_tiny": trained_tiny(configs.get("tiny"))}


def trained_tiny(result: dict[str, Any] | None) -> dict[str, Any] | None:
    """The int8 ratios of the trained tiny model: the chosen variant's paired speedup and its L2 change."""
    if not result or not result.get("chosen_int8") or not str(result.get("weights", "")).startswith("checkpoint"):
        return None
    label = result["chosen_int8"]
    row = next(r for r in result["rows"] if r["variant"] == label)
    paired = ((result.get("paired") or {}).get("variants") or {}).get(label) or {}
    pct, collision = l2_change_pct(row)
    note = (f"{label}: L2 change {fmt(pct, '+.2f')} %, collision change {fmt(collision, '+.2f')} points on "
            f"{result['held_out_samples']} held-out samples")
    return {"variant": label, "speedup": paired.get("speedup"), "speedup_ci": paired.get("speedup_ci"),
            "l2_change_pct": pct, "collision_change_pct": collision, "note": note}


def markdown_precision(result: dict[str, Any]) -> list[str]:
    lines = [
        "Speedups vs onnxruntime fp32 on the same inputs (per frame = the stateful service path). Accuracy on held-out "
        "synthetic samples: max |waypoint - fp32 waypoint| over all command modes (m), and the open-loop metrics "
        "(VAD-style average L2 in m, collision rate in %) with their change vs fp32.",
        "",
        "int8 recipe: static QDQ (QLinearConv nodes in the QOperator variant), per-channel int8 weights, uint8 "
        "activations, MinMax ranges from the calibration frames; convolutions only. The bev stage's MatMuls project BEV points into the cameras (metres, pixels): "
        "quantised, they moved the trained tiny model's waypoints by up to 1.6 m (convolutions only: 0.2 m).",
        "",
    ]
    for config, c in result["configs"].items():
        cpu = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in c["cpu"].items())
        lines += [f"**{config}** (`{c['model']}`, {c['weights']}; {c['calibration_samples']} calibration samples, "
                  f"{c['held_out_samples']} held out; CPU: {cpu})", "",
                  "| variant | per frame ms | speedup | image stage ms | speedup | max waypoint diff m | L2 avg m (change) | collision % (change) |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in c["rows"]:
            if "unsupported" in r:
                lines.append(f"| {r['variant']} | not run: {r['unsupported']} | | | | | | |")
                continue
            if "skipped" in r:
                lines.append(f"| {r['variant']} | - | | {fmt_ms(r['image_stage'])} | {fmt_x(r['image_stage_speedup'])} "
                             f"| {r['skipped']} | | |")
                continue
            vad = r["metrics"].get("vad") or next(iter(r["metrics"].values()), {})
            l2 = f"{fmt(vad.get('l2_avg_m'), '.3f')} ({fmt(vad.get('l2_change_m'), '+.3f')})"
            cr = f"{fmt(vad.get('collision_avg_pct'), '.2f')} ({fmt(vad.get('collision_change_pct'), '+.2f')})"
            lines.append(
                f"| {r['variant']} | {fmt_ms(r['per_frame'])} | **{fmt_x(r['per_frame_speedup'])}** | {fmt_ms(r['image_stage'])} "
                f"| {fmt_x(r['image_stage_speedup'])} | {fmt(r['max_waypoint_diff_m'], '.4f')} | {l2} | {cr} |"
            )
        paired = c.get("paired")
        if paired:
            parts = []
            for label, v in paired["variants"].items():
                ci = v.get("speedup_ci")
                parts.append(f"{label} {fmt_x(v['speedup'])}" + (f" (95 % interval {ci[0]:.2f} to {ci[1]:.2f})" if ci else "")
                             + f", {v['timing']['repeats']} rounds")
            lines += ["", f"Serving choice (fastest int8 that keeps L2 within {L2_CHANGE_PCT_MAX:g} % and collisions not higher): "
                      f"**{c['chosen_int8']}**. Against fp32 ({fmt_ms(paired['fp32'])} ms) in alternating rounds: "
                      + "; ".join(parts) + "."]
        lines.append("")
    weights = {c["weights"] for c in result["configs"].values()}
    if any(w.startswith("random-init") for w in weights):
        lines.append("A random-init model's metrics say nothing about driving; with random weights only the waypoint "
                     "difference is a meaningful accuracy cost. Pass `--checkpoint` (or ship `weights/tiny.safetensors`) "
                     "for the metric change of a trained model.")
    return lines
