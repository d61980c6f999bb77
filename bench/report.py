"""The headline ratios against DESIGN section 4, and the Markdown document.

``ratios_and_targets`` reads the section results; ``markdown`` renders the whole
run: the command, the machine, the targets table with pass/fail, then one part
per section (each section module renders its own tables).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

# ratio key -> (comparison, threshold, what DESIGN section 4 asks)
TARGETS: dict[str, tuple[str, float, str]] = {
    "ort_vs_torch_tiny": (">=", 2.5, "onnxruntime per frame >= 2.5x PyTorch eager at the run's threads (tiny)"),
    "ort_vs_torch_official": (">=", 2.5, "onnxruntime per frame >= 2.5x PyTorch eager at the run's threads (official)"),
    "ort_vs_best_torch_tiny": (">=", 1.0, "onnxruntime per frame >= the best PyTorch: eager at its best threads and "
                                          "OpenMP wait policy, or torch.compile (tiny)"),
    "ort_vs_best_torch_official": (">=", 1.0, "the same, official"),
    "stateful_vs_stateless_warp": (">=", 2.5, "stateful per frame >= 2.5x recomputing k + 1 frames (warp, official)"),
    "stateful_vs_stateless_project": (">=", 1.8, "stateful per frame >= 1.8x recomputing k + 1 frames (project, official)"),
    "stateful_vs_stateless_warp_tiny": (">=", 2.5, "the same, warp, tiny"),
    "stateful_vs_stateless_project_tiny": (">=", 1.8, "the same, project, tiny"),
    "service_overhead_pct": ("<=", 5.0, "service overhead <= 5 % of model time, concurrency 1, binary encoding (official)"),
    "service_overhead_pct_tiny": ("<=", 10.0, "service overhead <= 10 % of the tiny model time"),
    "image_stage_pct_of_peak": (">=", 70.0, "image stage (official) >= 70 % of measured fp32 matmul peak"),
    "tiny_frame_pct_of_peak": (">=", 50.0, "the served tiny warp frame (engine, stateful) >= 50 % of the measured fp32 peak"),
    "int8_speedup": (">=", 2.0, "int8 >= 2x fp32, accuracy cost stated"),
    "int8_speedup_trained_tiny": (">=", 1.5, "int8 >= 1.5x fp32 per frame on the trained tiny model"),
    "int8_l2_change_pct_trained_tiny": ("<=", 2.0, "its open-loop L2 change vs fp32 <= 2 % (collision not higher)"),
}
RATIO_KEYS = tuple(TARGETS)
VERDICTS = ("pass", "fail", "within noise")


def _get(d: Any, *path: Any) -> Any:
    for key in path:
        if isinstance(d, dict):
            d = d.get(key)
        else:
            return None
    return d


def verdict(value: float | None, ci: tuple[float, float] | list[float] | None, op: str, threshold: float) -> str | None:
    """``pass`` / ``fail`` / ``within noise`` (None when not measured).

    With an interval, a pass needs all of it on the right side of the threshold and
    a fail all of it on the wrong side; an interval that holds the threshold is
    within noise. Without one (too few samples) the value alone decides.
    """
    if value is None:
        return None
    if op not in (">=", "<="):
        raise ValueError(f"op must be >= or <=, got {op!r}")
    good = (lambda x: x >= threshold) if op == ">=" else (lambda x: x <= threshold)
    if ci is None:
        return "pass" if good(value) else "fail"
    lo, hi = float(ci[0]), float(ci[1])
    worst, best = (lo, hi) if op == ">=" else (hi, lo)
    if good(worst):
        return "pass"
    if not good(best):
        return "fail"
    return "within noise"


def _timing(d: Any) -> dict[str, Any] | None:
    return d if isinstance(d, dict) and d.get("median_ms") is not None else None


def _values(results: dict[str, Any]) -> dict[str, tuple[float | None, Any, str | None]]:
    """ratio key -> (value, its 95 % interval or None, the config it was measured on)."""
    from bench.timing import ratio_ci

    values: dict[str, tuple[float | None, Any, str | None]] = {}
    for config in ("tiny", "official"):
        pf = _get(results, "stages", "configs", config, "per_frame") or {}
        values[f"ort_vs_torch_{config}"] = (pf.get("speedup"), ratio_ci(_timing(pf.get("torch")), _timing(pf.get("onnxruntime"))), config)
        best = _get(results, "torch_best", "configs", config) or {}
        values[f"ort_vs_best_torch_{config}"] = (best.get("speedup"), best.get("speedup_ci"), config)
    stateful_config = _get(results, "stateful", "headline_config") or "tiny"
    rows = _get(results, "stateful", "rows") or []

    def interval(config: str, mode: str) -> Any:
        row = next((r for r in rows if r["config"] == config and r["temporal_mode"] == mode), None)
        return None if row is None else ratio_ci(_timing(row.get("stateless")), _timing(row.get("stateful_engine")))

    for mode in ("warp", "project"):
        values[f"stateful_vs_stateless_{mode}"] = (_get(results, "stateful", "headline", mode), interval(stateful_config, mode), stateful_config)
        values[f"stateful_vs_stateless_{mode}_tiny"] = (_get(results, "stateful", "by_config", "tiny", mode), interval("tiny", mode), "tiny")
    overhead_config = _get(results, "overhead", "headline_config") or "tiny"
    head = _get(results, "overhead", "headline") or {}
    values["service_overhead_pct"] = (head.get("overhead_pct"), head.get("overhead_pct_ci"), overhead_config)
    tiny = _get(results, "overhead", "headlines", "tiny") or {}
    values["service_overhead_pct_tiny"] = (tiny.get("overhead_pct"), tiny.get("overhead_pct_ci"), "tiny")
    roof = _get(results, "roofline", "headline") or {}
    values["image_stage_pct_of_peak"] = (roof.get("image_stage_pct_of_peak"), roof.get("image_stage_pct_of_peak_ci"), roof.get("config"))
    frame = _get(results, "roofline", "tiny_frame") or {}
    values["tiny_frame_pct_of_peak"] = (frame.get("pct_of_peak"), frame.get("pct_of_peak_ci"), "tiny" if frame else None)
    prec = _get(results, "precision", "headline") or {}
    values["int8_speedup"] = (prec.get("int8_speedup"), prec.get("int8_speedup_ci"), prec.get("config"))
    trained = _get(results, "precision", "trained_tiny") or {}
    values["int8_speedup_trained_tiny"] = (trained.get("speedup"), trained.get("speedup_ci"), "tiny" if trained else None)
    values["int8_l2_change_pct_trained_tiny"] = (trained.get("l2_change_pct"), None, "tiny" if trained else None)
    return values


def ratios_and_targets(results: dict[str, Any], smoke: bool) -> tuple[dict[str, float | None], dict[str, Any]]:
    """The headline numbers (None where their section did not run), their intervals and verdicts."""
    values = _values(results)
    ratios: dict[str, float | None] = {}
    targets: dict[str, Any] = {}
    for key, (op, threshold, text) in TARGETS.items():
        value, ci, config = values[key]
        ratios[key] = None if value is None else float(value)
        result = verdict(value, ci, op, threshold)
        notes = []
        if key == "image_stage_pct_of_peak" and config not in (None, "official"):
            notes.append(f"measured on {config}; the target is for official")
        if key == "int8_speedup" and _get(results, "precision", "headline", "accuracy"):
            notes.append(_get(results, "precision", "headline", "accuracy"))
        if key.startswith("int8_") and key.endswith("_trained_tiny"):
            notes.append(_get(results, "precision", "trained_tiny", "note") or "")
        if result == "within noise":
            notes.append(f"the 95 % interval {ci[0]:.2f} to {ci[1]:.2f} holds the target")
        if ci is None and value is not None and not key.startswith("int8_l2"):
            notes.append("no interval (fewer than 3 rounds)")
        bound = _frame_bound(key, config, results)
        if bound:
            notes.append(bound)
        why = _why(key, config, results) if result in ("fail", "within noise") else None
        if why:
            notes.append(why)
        if smoke and value is not None:
            notes.append("smoke run: one repetition, not a measurement")
        targets[key] = {
            "target": f"{op} {threshold:g}", "value": ratios[key], "ci95": list(ci) if ci else None,
            "verdict": result, "pass": None if result in (None, "within noise") else result == "pass",
            "config": config, "what": text, "note": "; ".join(n for n in notes if n) or None,
        }
    return ratios, targets


def _frame_bound(key: str, config: str | None, results: dict[str, Any]) -> str | None:
    """Beside every onnxruntime-vs-PyTorch verdict: how far any fp32 runtime could beat that PyTorch per frame
    (its per-frame time over per-frame FLOPs / the measured peak)."""
    if not key.startswith("ort_vs_") or config is None:
        return None
    peak = _get(results, "roofline", "peak", "peak_gflops")
    stages = _get(results, "roofline", "configs", config, "stages") or {}
    if not peak or not stages:
        return None
    flop = sum(s["flop_per_call"] for s in stages.values())
    floor_ms = flop / peak / 1e6
    if key.startswith("ort_vs_best_torch"):
        torch_ms = _get(results, "torch_best", "configs", config, "torch_ms")
    else:
        torch_ms = _get(results, "stages", "configs", config, "per_frame", "torch", "median_ms")
    if not torch_ms:
        return None
    return (f"per-frame fp32 bound {torch_ms / floor_ms:.2f}x ({flop / 1e9:.2f} GFLOP at the {peak:.0f} GFLOP/s peak "
            f"= {floor_ms:.1f} ms vs PyTorch {torch_ms:.1f} ms)")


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
    if key == "tiny_frame_pct_of_peak":
        frame = _get(results, "roofline", "tiny_frame") or {}
        if frame.get("ms_at_50_pct") is None:
            return None
        conv_ms = sum((frame.get("conv_kernel_ms") or {}).values())
        return (f"50 % needs {frame['ms_at_50_pct']:.1f} ms per frame; the convolution kernels alone take {conv_ms:.1f} ms "
                f"(with every other op free: {fmt(frame.get('conv_only_pct_of_peak'), '.0f')} % of peak), the rest is the "
                "head's hundreds of small ops and the bev stage's sampling and geometry (section 5)")
    if key == "int8_speedup_trained_tiny":
        rows = {r["variant"]: r for r in _get(results, "precision", "configs", "tiny", "rows") or []}
        fp32 = rows.get("onnxruntime fp32", {})
        best = max((r for r in rows.values() if r.get("per_frame") and r["variant"].startswith("int8")),
                   key=lambda r: r.get("per_frame_speedup") or 0.0, default=None)
        if not best or not fp32.get("image_stage"):
            return None
        return (f"the fastest int8 variant ({best['variant']}) is {fmt_x(best.get('per_frame_speedup'))} per frame, its image "
                f"stage {fmt_x(best.get('image_stage_speedup'))}: tiny's convolutions are small (16 to 128 channels) and a "
                "large share of the frame is in ops int8 does not touch (section 5's profile)")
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
    v = t.get("verdict")
    if v is None and t.get("pass") is not None:  # documents written before verdicts had three values
        v = "pass" if t["pass"] else "fail"
    return "not measured" if v is None else f"**{v}**"


def _ci_text(ci: list[float] | None) -> str:
    return "-" if not ci else f"{ci[0]:.2f} to {ci[1]:.2f}"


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
    lines.insert(-2, f"| load average at end | {m.get('load_average_at_end')} (the run's own servers and clients included) |")
    if m.get("foreign_cpu_share") is not None:
        lines.insert(-2, f"| CPU time used outside the run | {100 * m['foreign_cpu_share']:.1f} % of the machine's during the run |")
    busy = busy_text(m)
    if busy:
        lines += ["", busy]
    return lines


def busy_text(m: dict[str, Any]) -> str | None:
    """A warning when the machine was shared (None: quiet).

    The judge is the share of the CPU time during the run that went to processes outside
    it (``foreign_cpu_share``; over 10 % is busy); the load average counts the run's own
    servers and clients too, so it only decides for runs without that measurement: the
    1-minute load before or after the run above half the usable CPUs.
    """
    cores = m.get("usable_cpus") or 1
    foreign = m.get("foreign_cpu_share")
    if foreign is not None:
        if foreign <= FOREIGN_CPU_BUSY:
            return None
        return (f"**The machine was not quiet**: {100 * foreign:.0f} % of its CPU time during the run went to processes "
                "outside the benchmark, so absolute times are inflated and noisy, and thread scaling (especially "
                "PyTorch's OpenMP) suffers most. Compare ratios and their intervals, not milliseconds.")
    loads = {when: m.get(f"load_average_at_{when}") for when in ("start", "end")}
    busy = [f"{load[0]} at its {when}" for when, load in loads.items() if load and load[0] > 0.5 * cores]
    if not busy:
        return None
    return (f"**The machine was not quiet** (1-min load {' and '.join(busy)}, on {cores} CPUs): other processes "
            "shared the cores, so absolute times are inflated and noisy, and thread scaling (especially PyTorch's "
            "OpenMP) suffers most. Compare ratios and their intervals, not milliseconds.")


FOREIGN_CPU_BUSY = 0.10

# the soak page is written by `make soak` (bench/soak.py), not by this report: a link survives regeneration
SOAK_LINK = ("Soak (16 sessions for 10 minutes: p50/p99 over time, server RSS slope) and open-loop overload "
             "(4x capacity: 200 / 503 + Retry-After / timeouts): [SOAK.md](SOAK.md), written by `make soak`. "
             "The history store's write-through cost, failover and one replica against two: [FLEET.md](FLEET.md), "
             "written by `make bench-fleet`.")


# Sections of docs/BENCHMARKS.md written by runs of their own (``resworld bench <run>``), each between
# ``<!-- run: NAME -->`` and ``<!-- end run: NAME -->``: a full suite run keeps them, a run replaces only its own.
OWNED_BEGIN, OWNED_END = "<!-- run: {name} -->", "<!-- end run: {name} -->"


def _owned_spans(text: str) -> dict[str, tuple[int, int]]:
    """Where each owned section is: (start of its begin marker, end of its end marker), in page order."""
    spans: dict[str, tuple[int, int]] = {}
    at = 0
    prefix = OWNED_BEGIN.split("{name}")[0]
    while (start := text.find(prefix, at)) >= 0:
        name = text[start + len(prefix):text.index(" -->", start)]
        end_marker = OWNED_END.format(name=name)
        end = text.find(end_marker, start)
        if end < 0:
            raise ValueError(f"owned section {name!r} has no end marker {end_marker!r}")
        spans[name] = (start, end + len(end_marker))
        at = end + len(end_marker)
    return spans


def owned_sections(text: str) -> dict[str, str]:
    """Every owned section of a page, by name, in page order: its Markdown without the markers."""
    out = {}
    for name, (start, end) in _owned_spans(text).items():
        out[name] = text[start + len(OWNED_BEGIN.format(name=name)):end - len(OWNED_END.format(name=name))].strip()
    return out


def with_owned_sections(page: str, sections: dict[str, str]) -> str:
    """``page`` with ``sections`` (name -> the section's Markdown, no markers) in place of its own copies.

    A section the page has is replaced where it stands; a new one is appended at the end.
    """
    for name, body in sections.items():
        block = f"{OWNED_BEGIN.format(name=name)}\n{body.strip()}\n{OWNED_END.format(name=name)}"
        span = _owned_spans(page).get(name)
        page = page[:span[0]] + block + page[span[1]:] if span else page.rstrip() + "\n\n" + block + "\n"
    return page


def write_owned_section(path: str | Path, name: str, body: str) -> None:
    """Write one run's section into the page at ``path`` (created if missing), the rest unchanged."""
    path = Path(path)
    page = path.read_text() if path.is_file() else "# Benchmarks\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(with_owned_sections(page, {name: body}))


def markdown(doc: dict[str, Any], command: str) -> str:
    from bench.suite import SECTIONS

    lines = ["# Benchmarks", "", f"Generated by `{command}` on {doc['generated_at']} in {doc['duration_s']:.0f} s. "
             "Regenerate the full run with `make bench`; every number below is also in the JSON "
             f"(`{doc.get('json_path') or 'see --json'}`).", "",
             SOAK_LINK, ""]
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
    lines += ["## Targets (DESIGN section 4)", "",
              "A verdict needs the whole 95 % bootstrap interval (over the alternating rounds) on one side of the target; "
              "an interval that holds the target is **within noise**.", "",
              "| ratio | measured | 95 % interval | target | result | on | note |", "|---|---|---|---|---|---|---|"]
    for key, t in doc["targets"].items():
        value = fmt(t["value"], ".2f")
        lines.append(f"| `{key}` | {value} | {_ci_text(t.get('ci95'))} | {t['target']} | {_verdict(t)} | {t['config'] or '-'} "
                     f"| {t['note'] or ''} |")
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
