"""The headline ratios against DESIGN section 4, and the Markdown document.

``ratios_and_targets`` reads the section results; ``markdown`` renders the whole
run: the command, the machine, the targets table with pass/fail, then one part
per section (each section module renders its own tables).
"""

from __future__ import annotations

import importlib
from typing import Any

# ratio key -> (comparison, threshold, what DESIGN section 4 asks)
TARGETS: dict[str, tuple[str, float, str]] = {
    "ort_vs_torch_tiny": (">=", 2.5, "onnxruntime per frame >= 2.5x PyTorch eager (tiny)"),
    "ort_vs_torch_official": (">=", 2.5, "onnxruntime per frame >= 2.5x PyTorch eager (official)"),
    "stateful_vs_stateless_warp": (">=", 2.5, "stateful per frame >= 2.5x recomputing k + 1 frames (warp, official)"),
    "stateful_vs_stateless_project": (">=", 1.8, "stateful per frame >= 1.8x recomputing k + 1 frames (project, official)"),
    "stateful_vs_stateless_warp_tiny": (">=", 2.5, "the same, warp, tiny"),
    "stateful_vs_stateless_project_tiny": (">=", 1.8, "the same, project, tiny"),
    "service_overhead_pct": ("<=", 5.0, "service overhead <= 5 % of model time, concurrency 1, binary encoding (official)"),
    "service_overhead_pct_tiny": ("<=", 5.0, "the same with the tiny model (20 ms per frame)"),
    "image_stage_pct_of_peak": (">=", 70.0, "image stage (official) >= 70 % of measured fp32 matmul peak"),
    "int8_speedup": (">=", 2.0, "int8 >= 2x fp32, accuracy cost stated"),
}
RATIO_KEYS = tuple(TARGETS)


def _get(d: Any, *path: Any) -> Any:
    for key in path:
        if isinstance(d, dict):
            d = d.get(key)
        else:
            return None
    return d


def ratios_and_targets(results: dict[str, Any], smoke: bool) -> tuple[dict[str, float | None], dict[str, Any]]:
    """The seven headline numbers (None where their section did not run) and their verdicts."""
    values: dict[str, tuple[float | None, str | None]] = {}
    values["ort_vs_torch_tiny"] = (_get(results, "stages", "configs", "tiny", "per_frame", "speedup"), "tiny")
    values["ort_vs_torch_official"] = (_get(results, "stages", "configs", "official", "per_frame", "speedup"), "official")
    stateful_config = _get(results, "stateful", "headline_config") or "tiny"
    for mode in ("warp", "project"):
        values[f"stateful_vs_stateless_{mode}"] = (_get(results, "stateful", "headline", mode), stateful_config)
        values[f"stateful_vs_stateless_{mode}_tiny"] = (_get(results, "stateful", "by_config", "tiny", mode), "tiny")
    values["service_overhead_pct"] = (_get(results, "overhead", "headline", "overhead_pct"), _get(results, "overhead", "headline_config") or "tiny")
    values["service_overhead_pct_tiny"] = (_get(results, "overhead", "headlines", "tiny", "overhead_pct"), "tiny")
    roof = _get(results, "roofline", "headline") or {}
    values["image_stage_pct_of_peak"] = (roof.get("image_stage_pct_of_peak"), roof.get("config"))
    prec = _get(results, "precision", "headline") or {}
    values["int8_speedup"] = (prec.get("int8_speedup"), prec.get("config"))

    ratios: dict[str, float | None] = {}
    targets: dict[str, Any] = {}
    for key, (op, threshold, text) in TARGETS.items():
        value, config = values[key]
        ratios[key] = None if value is None else float(value)
        verdict = None if value is None else (value >= threshold if op == ">=" else value <= threshold)
        note = None
        if key == "image_stage_pct_of_peak" and config not in (None, "official"):
            note = f"measured on {config}; the target is for official"
        if key == "int8_speedup" and prec.get("accuracy"):
            note = prec["accuracy"]
        why = _why(key, config, results) if verdict is False else None
        if why:
            note = (note + "; " if note else "") + why
        if smoke and value is not None:
            note = (note + "; " if note else "") + "smoke run: one repetition, not a measurement"
        targets[key] = {"target": f"{op} {threshold:g}", "value": ratios[key], "pass": verdict, "config": config, "what": text, "note": note}
    return ratios, targets


def _why(key: str, config: str | None, results: dict[str, Any]) -> str | None:
    """What bounds a missed target, from the sections' own numbers (None when they did not run)."""
    if key.startswith("ort_vs_torch"):
        image = _get(results, "roofline", "configs", config, "stages", "image_stage") or {}
        parts = []
        if image.get("torch_pct_of_peak") is not None and image.get("fp32_speedup_bound_vs_torch") is not None:
            parts.append(f"PyTorch already runs the image stage at {image['torch_pct_of_peak']:.0f} % of the fp32 peak "
                         f"(onnxruntime {image['pct_of_peak']:.0f} %): fp32 bound {image['fp32_speedup_bound_vs_torch']:.2f}x there")
        rows = {r["variant"]: r for r in _get(results, "precision", "configs", config, "rows") or []}
        int8_variant = _get(results, "precision", "headline", "variant")
        int8, torch_fp32 = rows.get(int8_variant, {}), rows.get("PyTorch fp32", {})
        if int8.get("per_frame") and torch_fp32.get("per_frame"):
            parts.append(f"onnxruntime int8 is {torch_fp32['per_frame']['median_ms'] / int8['per_frame']['median_ms']:.2f}x "
                         "PyTorch fp32 per frame (section 6)")
        return "; ".join(parts) or None
    if key.startswith("stateful_vs_stateless"):
        mode = "warp" if "_warp" in key else "project"
        row = next((r for r in _get(results, "stateful", "rows") or [] if r["config"] == config and r["temporal_mode"] == mode), None)
        if row is None:
            return None
        bounds = [f"FLOP bound {row['flop_bound']:.2f}x"]
        if row.get("time_bound"):
            bounds.append(f"time bound {row['time_bound']:.2f}x (section 2)")
        return ", ".join(bounds)
    if key.startswith("service_overhead"):
        head = _get(results, "overhead", "headlines", config) or {}
        if head.get("overhead_ms") is None:
            return None
        floor = _get(results, "overhead", "http_floor_ms")
        return (f"{head['overhead_ms']:.1f} ms per request, about fixed, on {head['model_ms']:.1f} ms of model time"
                + (f"; an empty HTTP round trip alone is {floor:.1f} ms" if floor else ""))
    return None


# --------------------------------------------------------------------------- formatting


def fmt(x: Any, spec: str = ".2f", none: str = "-") -> str:
    if x is None:
        return none
    try:
        return format(x, spec)
    except (TypeError, ValueError):
        return str(x)


def fmt_ms(timing: dict[str, Any] | None) -> str:
    return "-" if not timing else fmt(timing.get("median_ms"), ".2f")


def fmt_x(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}x"


def fmt_bytes(n: float | None) -> str:
    if n is None:
        return "-"
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if abs(n) >= size:
            return f"{n / size:.2f} {unit}"
    return f"{n:.0f} B"


def _verdict(t: dict[str, Any]) -> str:
    if t["pass"] is None:
        return "not measured"
    return "**pass**" if t["pass"] else "**fail**"


def _machine_lines(m: dict[str, Any]) -> list[str]:
    isa = m.get("isa") or {}
    have = [k for k, v in isa.items() if v]
    lacking = [k for k, v in isa.items() if not v]
    v = m.get("versions") or {}
    lines = [
        "| | |",
        "|---|---|",
        f"| CPU | {m.get('cpu_model')} ({fmt(m.get('cpu_mhz'), '.0f')} MHz{', virtual machine' if m.get('hypervisor') else ''}) |",
        f"| cores | {m.get('physical_cores')} physical, {m.get('logical_cpus')} logical, {m.get('usable_cpus')} usable |",
        f"| threads used | {m.get('threads_used')} (PyTorch = onnxruntime intra-op = server) |",
        f"| ISA | {', '.join(have) or '-'}{'; lacking ' + ', '.join(lacking) if lacking else ''} |",
        f"| memory | {fmt_bytes(m.get('memory_bytes'))} |",
        f"| load average at start | {m.get('load_average_at_start')} (niceness {m.get('niceness')}) |",
        f"| versions | onnxruntime {v.get('onnxruntime')}, torch {v.get('torch')}, onnx {v.get('onnx')}, numpy {v.get('numpy')}, python {v.get('python')} |",
        f"| platform | {m.get('platform')} |",
    ]
    load = m.get("load_average_at_start")
    cores = m.get("usable_cpus") or 1
    if load and load[0] > 0.5 * cores:
        lines += ["", f"**The machine was busy when this run started** (1-min load {load[0]} on {cores} CPUs): "
                      "other processes shared the cores, so absolute times are inflated and noisy, and thread "
                      "scaling (especially PyTorch's OpenMP) suffers most. Compare ratios, not milliseconds."]
    return lines


def markdown(doc: dict[str, Any], command: str) -> str:
    from bench.suite import SECTIONS

    lines = ["# Benchmarks", "", f"Generated by `{command}` on {doc['generated_at']} in {doc['duration_s']:.0f} s. "
             "Regenerate the full run with `make bench`; every number below is also in the JSON "
             f"(`{doc.get('json_path') or 'see --json'}`).", ""]
    if not doc.get("complete", True):
        lines += ["> **Incomplete**: the run is still going or was stopped; only the sections below finished.", ""]
    if doc["smoke"]:
        lines += ["> **Smoke run** (`--smoke`): tiny sizes, one repetition, official config skipped. It tests the "
                  "benchmark code; its numbers are not measurements.", ""]
    lines += ["## Machine", ""] + _machine_lines(doc["machine"]) + [""]
    o = doc.get("options") or {}
    if o:
        entries = ", ".join(f"`{k}={v}`" for k, v in (o.get("ort_config") or {}).items()) or "none (the service's defaults)"
        lines += [f"Run options: timed repetitions per measurement {o.get('repeats')} (a measurement stops after "
                  f"{o.get('budget_s')} s once it has 3), warm-up calls {o.get('warmup')}, extra onnxruntime session "
                  f"entries: {entries}.", ""]
    lines += ["## Targets (DESIGN section 4)", "", "| ratio | measured | target | result | on | note |", "|---|---|---|---|---|---|"]
    for key, t in doc["targets"].items():
        value = fmt(t["value"], ".2f")
        lines.append(f"| `{key}` | {value} | {t['target']} | {_verdict(t)} | {t['config'] or '-'} | {t['note'] or ''} |")
    lines.append("")
    models = doc.get("models") or {}
    if models:
        lines += ["Models: " + "; ".join(
            f"`{n}` ({m['config']}, {m['temporal_mode']}, {m['parameters'] / 1e6:.2f} M parameters, {m['weights_source']})"
            for n, m in models.items()), ""]
    for name, result in doc["sections"].items():
        module_name, title = SECTIONS[name]
        module = importlib.import_module(module_name)
        lines += [f"## {title}", ""]
        lines += getattr(module, f"markdown_{name}")(result)
        lines.append("")
    if doc["errors"]:
        lines += ["## Sections that failed", ""]
        lines += [f"- `{name}`: {err}" for name, err in doc["errors"].items()]
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"
