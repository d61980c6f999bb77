"""``make soak``: a long closed-loop soak, then an open-loop overload, on the shipped model.

    resworld bench soak --model-dir weights/tiny-export                    # 16 sessions x 10 min, then 4x capacity x 1 min
    resworld bench soak --soak-s 20 --overload-s 10 --markdown /tmp/soak.md --json /tmp/soak.json   # a quick check

Starts ``resworld serve`` itself (``resworld_fleet.process.ServerProcess``) on an exported
model directory and drives it with the load tester (``clients.loadtest``):

1. **soak**: ``--sessions`` closed-loop sessions for ``--soak-s`` seconds in soak
   mode (no stability stop), with per-window p50/p99, the server's RSS read from
   ``/proc/PID/status`` and its slope in MiB/min. The soak's throughput is the
   measured capacity.
2. **overload**: open loop at ``--overload`` x that capacity for ``--overload-s``
   seconds: requests sent on schedule whatever the replies, counted as 200, 503 +
   Retry-After, timeouts past ``--deadline-s`` and other, with the p99 of the
   accepted ones.

Writes a Markdown page (``docs/SOAK.md``, linked from ``docs/BENCHMARKS.md``, which
``bench/report.py`` regenerates without touching this page) and the same numbers as
JSON (``docs/soak.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class SoakConfig:
    """One ``make soak`` run. Times in seconds."""

    model_dir: Path = Path("weights/tiny-export")
    sessions: int = 16
    soak_s: float = 600.0
    window_s: float = 30.0  # soak timeline resolution
    overload: float = 4.0  # open-loop rate as a multiple of the measured capacity
    overload_s: float = 60.0
    deadline_s: float = 5.0  # an open-loop request not answered by then is a timeout
    warmup_s: float = 5.0
    threads: int = 0  # onnxruntime intra-op threads of the server (0 = its default)
    scenes: int = 4  # rendered scenes, shared round-robin by the sessions
    scene_frames: int = 36
    rss_interval_s: float = 5.0
    seed: int = 0

    def __post_init__(self) -> None:
        problems = []
        if self.sessions < 1 or self.scenes < 1 or self.scene_frames < 2:
            problems.append("sessions and scenes must be >= 1, scene_frames >= 2")
        for name in ("soak_s", "window_s", "overload", "overload_s", "deadline_s", "rss_interval_s"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0")
        if self.warmup_s < 0 or self.threads < 0:
            problems.append("warmup_s and threads must be >= 0")
        if problems:
            raise ValueError("; ".join(problems))


def run(cfg: SoakConfig, log=print) -> dict[str, Any]:
    """Start the server, soak it, overload it; return the JSON-ready result."""
    from clients.loadtest import LoadConfig, prepare_scenes, report
    from clients.loadtest import run as run_load
    from clients.sdk import ResWorldClient
    from resworld_fleet.process import ServerProcess

    if not (cfg.model_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"{cfg.model_dir / 'manifest.json'} not found: export a model there first (`make export`, or `make ship-export` for the shipped one)")
    settings = {"RESWORLD_INTRA_OP_THREADS": str(cfg.threads)}
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    with ServerProcess(cfg.model_dir, settings) as server:
        with ResWorldClient(server.url) as client:
            info = client.model()
        # a window never longer than a fifth of the soak, so a short check still has a timeline
        window = min(cfg.window_s, cfg.soak_s / 5)
        soak_cfg = LoadConfig(url=server.url, concurrency=(cfg.sessions,), soak=True, warmup_s=cfg.warmup_s, window_s=window,
                              max_duration_s=cfg.warmup_s + cfg.soak_s, max_requests=10**9, encoding="msgpack",
                              scene_frames=cfg.scene_frames, server_pid=server.pid, rss_interval_s=cfg.rss_interval_s,
                              seed=cfg.seed)
        log(f"soak: rendering {min(cfg.scenes, cfg.sessions)} scenes")
        scenes = prepare_scenes(soak_cfg, info, min(cfg.scenes, cfg.sessions))
        log(f"soak: {cfg.sessions} sessions for {cfg.soak_s:g} s on {server.url} (pid {server.pid})")
        soak = run_load(soak_cfg, progress=None, scenes=scenes)
        (soak_level,) = soak.levels
        if soak_level.summary is None or soak_level.summary.ok == 0:
            raise RuntimeError(f"the soak got no replies ({soak_level.stop_reason}): {server.log_tail()}")
        capacity = soak_level.summary.throughput_fps
        rate = cfg.overload * capacity
        open_cfg = LoadConfig(url=server.url, concurrency=(cfg.sessions,), open_loop_rates=(rate,), arrival="poisson",
                              warmup_s=min(cfg.warmup_s, cfg.overload_s / 5), window_s=min(cfg.window_s, cfg.overload_s / 5),
                              max_duration_s=cfg.overload_s, max_requests=10**9, timeout_s=cfg.deadline_s, encoding="msgpack",
                              scene_frames=cfg.scene_frames, server_pid=server.pid, rss_interval_s=cfg.rss_interval_s,
                              seed=cfg.seed)
        log(f"overload: open loop at {rate:.1f} requests/s ({cfg.overload:g} x {capacity:.1f} frames/s) for {cfg.overload_s:g} s")
        overload = run_load(open_cfg, progress=None, scenes=scenes)
    for result in (soak, overload):
        log(report.table(result))
    return {
        "generated_at": started,
        "duration_s": time.perf_counter() - t0,
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "model": soak.model,
        "capacity_fps": capacity,
        "overload_rate": rate,
        "soak": json.loads(report.to_json(soak)),
        "overload_run": json.loads(report.to_json(overload)),
    }


def _f(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def markdown(doc: dict[str, Any], command: str) -> str:
    """The soak page: the timeline, the memory slope and the overload outcome."""
    cfg = doc["config"]
    (soak,) = doc["soak"]["levels"]
    (over,) = doc["overload_run"]["levels"]
    s = soak["summary"]
    rss = soak["rss"]
    rss_at = {}  # window start -> the RSS sample nearest to it
    for w in soak["series"]:
        near = min(rss, key=lambda r: abs(r["t_s"] - w["start_s"]), default=None)  # both from the level start
        rss_at[w["start_s"]] = None if near is None else near["rss_bytes"] / 2**20
    m = doc["model"]
    lines = [
        "# Soak and overload",
        "",
        f"Generated by `{command}` on {doc['generated_at']} in {doc['duration_s']:.0f} s "
        f"({doc['machine']['cpus']} CPUs, {doc['machine']['platform']}); the numbers are also in the JSON. "
        f"Model `{m['name']}` {m['version']} ({m['hash']}, {m['temporal_mode']}, trained: {m['trained']}), "
        f"server started by `bench/soak.py` with onnxruntime intra-op threads {cfg['threads']} (0 = default).",
        "",
        f"## Soak: {cfg['sessions']} closed-loop sessions for {cfg['soak_s']:g} s",
        "",
        f"Throughput {s['throughput_fps']:.2f} frames/s (the measured capacity), latency p50 {_f(s['latency_ms']['p50'])} ms, "
        f"p99 {_f(s['latency_ms']['p99'])} ms, {s['ok']} replies, errors {sum(s['errors'].values())}"
        + (f" ({', '.join(f'{k} x{v}' for k, v in s['errors'].items())})" if s["errors"] else "") + ". "
        f"Server RSS (`VmRSS`) {_f(rss[0]['rss_bytes'] / 2**20 if rss else None)} -> "
        f"{_f(rss[-1]['rss_bytes'] / 2**20 if rss else None)} MiB over {len(rss)} samples, least-squares slope after the warm-up "
        f"**{_f(soak['rss_slope_mib_per_min'], '+.2f')} MiB/min**.",
        "",
        "| window start s | frames/s | p50 ms | p99 ms | errors | RSS MiB |",
        "|---|---|---|---|---|---|",
    ]
    for w in soak["series"]:
        lines.append(f"| {w['start_s']:.0f} | {w['throughput_fps']:.2f} | {_f(w['p50_ms'])} | {_f(w['p99_ms'])} | "
                     f"{w['errors']:.0f} | {_f(rss_at[w['start_s']])} |")
    o = over["outcomes"]
    lines += [
        "",
        f"## Overload: open loop at {cfg['overload']:g} x capacity for {cfg['overload_s']:g} s",
        "",
        f"Poisson arrivals at {doc['overload_rate']:.1f} requests/s ({cfg['overload']:g} x {doc['capacity_fps']:.2f}), each sent "
        f"on schedule whatever the replies (an idle session takes it, a new one joins when all are busy); deadline "
        f"{cfg['deadline_s']:g} s. Counted after the warm-up.",
        "",
        "| offered /s | sent | 200 | 503 + Retry-After | timeout | other | accepted /s | accepted p50 ms | accepted p99 ms | peak sessions |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| {doc['overload_rate']:.1f} | {o['sent']} | {o['ok']} | {o['overloaded']} | {o['timeout']} | {o['other']} | "
        f"{over['summary']['throughput_fps']:.2f} | {_f(o['accepted_latency_ms']['p50'])} | {_f(o['accepted_latency_ms']['p99'])} | "
        f"{over['peak_sessions']} |",
        "",
        "Status codes: " + ", ".join(f"`{k}` x{v}" for k, v in o["by_status"].items()) + ".",
        "",
    ]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``resworld bench soak`` (also ``python -m bench.soak``)."""
    d = SoakConfig()
    parser.add_argument("--model-dir", default=str(d.model_dir), help="exported model (default %(default)s)")
    parser.add_argument("--sessions", type=int, default=d.sessions, help="closed-loop soak sessions (default %(default)s)")
    parser.add_argument("--soak-s", type=float, default=d.soak_s, help="soak length, s (default %(default)s)")
    parser.add_argument("--window-s", type=float, default=d.window_s, help="soak timeline window, s (default %(default)s)")
    parser.add_argument("--overload", type=float, default=d.overload, help="open-loop rate / capacity (default %(default)s)")
    parser.add_argument("--overload-s", type=float, default=d.overload_s, help="open-loop length, s (default %(default)s)")
    parser.add_argument("--deadline-s", type=float, default=d.deadline_s, help="open-loop timeout, s (default %(default)s)")
    parser.add_argument("--warmup-s", type=float, default=d.warmup_s, help="excluded warm-up, s (default %(default)s)")
    parser.add_argument("--threads", type=int, default=d.threads, help="server onnxruntime intra-op threads (default %(default)s)")
    parser.add_argument("--markdown", default="docs/SOAK.md", help="(default %(default)s)")
    parser.add_argument("--json", default="docs/soak.json", help="(default %(default)s)")


def command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this run, every flag spelled out (the page's first line quotes it)."""
    flags = ("model_dir", "sessions", "soak_s", "window_s", "overload", "overload_s", "deadline_s", "warmup_s", "threads", "markdown", "json")
    parts = ["resworld", "bench", "soak"]
    for name in flags:
        value = getattr(args, name)
        parts += ["--" + name.replace("_", "-"), f"{value:g}" if isinstance(value, float) else str(value)]
    return shlex.join(parts)


def run_command(args: argparse.Namespace) -> int:
    """``resworld bench soak``: run, then write the Markdown page and the JSON."""
    try:
        cfg = SoakConfig(model_dir=Path(args.model_dir), sessions=args.sessions, soak_s=args.soak_s, window_s=args.window_s,
                         overload=args.overload, overload_s=args.overload_s, deadline_s=args.deadline_s,
                         warmup_s=args.warmup_s, threads=args.threads)
    except ValueError as exc:
        print(f"resworld bench soak: {exc}", file=sys.stderr)
        return 2
    doc = run(cfg, log=lambda line: print(line, file=sys.stderr, flush=True))
    Path(args.json).write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    Path(args.markdown).write_text(markdown(doc, command_line(args)))
    print(f"wrote {args.markdown} and {args.json}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="resworld bench soak", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_command(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
