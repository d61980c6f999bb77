"""Outputs of a load-test run: a fixed-width table, the same numbers as JSON and CSV.

One table row (and one CSV row) per level, from the level's summary: the merge of
its last ``stable_windows`` measurement windows. Latencies in milliseconds.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

from .runner import LevelResult, RunResult
from .stats import SERVER_FIELDS

# (header, width, value of a level's flattened row)
COLUMNS: tuple[tuple[str, int, str], ...] = (
    ("level", 18, "level"),
    ("sess", 5, "sessions"),
    ("win", 4, "windows"),
    ("stable", 7, "stable"),
    ("frames/s", 9, "throughput_fps"),
    ("p50", 8, "latency_p50_ms"),
    ("p90", 8, "latency_p90_ms"),
    ("p95", 8, "latency_p95_ms"),
    ("p99", 8, "latency_p99_ms"),
    ("max", 8, "latency_max_ms"),
    ("err", 5, "errors"),
    ("drop", 5, "dropped"),
    ("queue", 7, "server_queue_ms"),
    ("image", 7, "server_image_ms"),
    ("bev", 7, "server_bev_ms"),
    ("head", 7, "server_head_ms"),
    ("srv", 7, "server_total_ms"),
    ("ovh", 7, "overhead_ms"),
    ("batch", 6, "batch_size_mean"),
)


def level_row(level: LevelResult) -> dict[str, Any]:
    """A level's summary as one flat dict (the CSV row; the table shows a subset)."""
    s = level.summary
    row: dict[str, Any] = {
        "level": level.name,
        "sessions": level.sessions,
        "request_rate": level.request_rate,
        "windows": len(level.windows),
        "stable": level.stable,
        "stop_reason": level.stop_reason,
        "sent": level.sent,
    }
    if s is None:
        return row
    row.update(
        {
            "duration_s": s.duration_s,
            "count": s.count,
            "ok": s.ok,
            "errors": sum(s.errors.values()),
            "errors_by_kind": ";".join(f"{k}={v}" for k, v in s.errors.items()),
            "dropped": s.dropped,
            "throughput_fps": s.throughput_fps,
        }
    )
    for key, value in s.latency_ms.items():
        row[f"latency_{key}_ms"] = value
    for name in SERVER_FIELDS:
        stats = s.server_ms.get(name, {})
        row[f"server_{name.removesuffix('_ms')}_ms"] = stats.get("mean")
        row[f"server_{name.removesuffix('_ms')}_p99_ms"] = stats.get("p99")
    row["overhead_ms"] = s.overhead_ms
    row["batch_size_mean"] = s.batch_size_mean
    row["stand_in_rate"] = s.stand_in_rate
    if s.schedule_delay_ms is not None:
        row["schedule_delay_p50_ms"] = s.schedule_delay_ms.get("p50")
        row["schedule_delay_p99_ms"] = s.schedule_delay_ms.get("p99")
    if level.outcomes is not None:
        o = level.outcomes
        row.update({"open_sent": o.sent, "open_ok": o.ok, "open_503_retry_after": o.overloaded, "open_timeout": o.timeout,
                    "open_other": o.other, "accepted_p99_ms": o.accepted_p99_ms, "peak_sessions": level.peak_sessions})
    if level.rss:
        row["rss_first_mib"] = level.rss[0].rss_bytes / 2**20
        row["rss_last_mib"] = level.rss[-1].rss_bytes / 2**20
        row["rss_slope_mib_per_min"] = level.rss_slope_mib_per_min
    return row


def level_details(level: LevelResult) -> list[str]:
    """Open-loop outcomes, the soak timeline and the server's RSS of one level (none for a sweep level)."""
    lines = []
    o = level.outcomes
    if o is not None:
        p99 = "-" if o.accepted_p99_ms is None else f"{o.accepted_p99_ms:.1f} ms"
        status = ", ".join(f"{k} x{v}" for k, v in o.by_status.items())
        lines.append(f"{level.name}: sent {o.sent}, ok {o.ok}, 503 + Retry-After {o.overloaded}, timeout {o.timeout}, "
                     f"other {o.other}; accepted p99 {p99}; peak sessions {level.peak_sessions}; by status: {status}")
    if len(level.series) > 1 and (level.rss or o is not None or level.stop_reason == "duration"):
        lines.append(f"{level.name} timeline: " + "  ".join(
            f"{w['start_s']:.0f}s {_num(w['p50_ms'])}/{_num(w['p99_ms'])}" for w in level.series) + "  (p50/p99 ms)")
    if level.rss:
        first, last = level.rss[0].rss_bytes / 2**20, level.rss[-1].rss_bytes / 2**20
        slope = "-" if level.rss_slope_mib_per_min is None else f"{level.rss_slope_mib_per_min:+.2f} MiB/min"
        lines.append(f"{level.name} server RSS: {first:.1f} -> {last:.1f} MiB over {len(level.rss)} samples, slope {slope}")
    return lines


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}" if abs(value) >= 100 else f"{value:.1f}"


def _cell(value: Any, width: int) -> str:
    if value is None:
        text = "-"
    elif isinstance(value, bool):
        text = "yes" if value else "no"
    elif isinstance(value, float):
        text = f"{value:.2f}" if abs(value) < 100 else f"{value:.1f}" if abs(value) < 10_000 else f"{value:.0f}"
    else:
        text = str(value)
    if len(text) > width:
        text = text[: width - 1] + "~"
    return text.rjust(width) if not isinstance(value, str) else text.ljust(width)


def table(result: RunResult) -> str:
    """The fixed-width result table (one line per level) with a short header."""
    cfg = result.config
    model = result.model
    lines = [
        f"ResWorld load test: {cfg['url']}  model {model['name']} {model['version']} ({model['hash']}, {model['temporal_mode']})",
        f"mode {cfg['mode']}"
        + (f" at {cfg['frame_rate_hz']:g} Hz/session" if cfg["frame_rate_hz"] else "")
        + (f", {cfg['arrival']} arrivals" if cfg["mode"] == "request_rate" else "")
        + f", {cfg['transport']} {cfg['encoding']} {cfg['image_format']}, scene stream {cfg['stream_rate']}; "
        + (f"windows of {cfg['window_count']} replies" if cfg["window_count"] else f"windows of {cfg['window_s']:g} s")
        + (", each level for its whole time (no stability stop)" if cfg["soak"] or cfg["mode"] == "open_loop"
           else f", stable: last {cfg['stable_windows']} within {cfg['stability_pct']:g}%")
        + f", warm-up {cfg['warmup_s']:g} s",
        "latency ms (client, send to reply); server ms = reply timing means; ovh = latency mean - server total mean",
        " ".join(_cell(h, w) if i == 0 else h.rjust(w) for i, (h, w, _) in enumerate(COLUMNS)),
    ]
    lines.append("-" * len(lines[-1]))
    for level in result.levels:
        row = level_row(level)
        lines.append(" ".join(_cell(row.get(key), w) for _, w, key in COLUMNS))
    for level in result.levels:
        s = level.summary
        if s is not None and s.errors:
            lines.append(f"errors at {level.name}: " + ", ".join(f"{k} x{v}" for k, v in s.errors.items()))
    for level in result.levels:
        lines.extend(level_details(level))
    lines.append(f"run: {result.duration_s:.1f} s ({result.stop_reason}), scenes prepared in {result.prepare_s:.1f} s (not measured)")
    return "\n".join(lines)


def to_json(result: RunResult) -> str:
    return json.dumps(result.to_dict(), indent=1, allow_nan=False)


def to_csv(result: RunResult) -> str:
    rows = [level_row(level) for level in result.levels]
    keys: list[str] = []
    for row in rows:
        keys.extend(k for k in row if k not in keys)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def write(result: RunResult, json_path: str | Path | None = None, csv_path: str | Path | None = None) -> None:
    if json_path:
        Path(json_path).write_text(to_json(result) + "\n")
    if csv_path:
        Path(csv_path).write_text(to_csv(result))
