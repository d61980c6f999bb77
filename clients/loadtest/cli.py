"""``resworld loadtest``: perf_analyzer-style load test of a running service."""

from __future__ import annotations

import argparse
import sys


def _ints(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one value")
    return values


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one value")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from clients.sdk.client import DEFAULT_URL

    parser.epilog = "Only loopback targets unless --allow-remote. Numbers: docs/clients.md."
    load = parser.add_argument_group("load")
    load.add_argument("--url", default=DEFAULT_URL, help="service base URL (default %(default)s)")
    load.add_argument("--concurrency", type=_ints, default=(1,), help="sessions per level, a sweep: 1,2,4,8 (default 1)")
    load.add_argument("--frame-rate-hz", type=float, default=None,
                      help="per-session camera rate in Hz (e.g. 2, 12); default closed loop. The scenes are the world's "
                      "keyframes at <= 2 Hz, else its 12 Hz frames (also in closed loop)")
    load.add_argument("--request-rate", type=_floats, default=None, help="request-rate levels, frames/s over all sessions (a sweep: 4,8)")
    load.add_argument("--open-loop", type=_floats, default=None, metavar="RATES",
                      help="open-loop levels, requests/s sent whatever the replies (perf_analyzer's request-rate mode); "
                      "counts 200, 503 + Retry-After, timeouts past --timeout-s, other")
    load.add_argument("--arrival", choices=("poisson", "constant"), default="poisson", help="request-rate arrival process (default %(default)s)")
    load.add_argument("--sessions", type=int, default=None, help="request-rate session pool (default: max --concurrency)")
    load.add_argument("--max-backlog", type=int, default=None, help="request-rate: arrivals waiting beyond this are dropped (default 4 x sessions)")
    load.add_argument("--transport", choices=("http", "ws"), default="http", help="POST /v1/plan or one websocket per session (default %(default)s)")
    load.add_argument("--encoding", choices=("json", "msgpack"), default="json", help="body encoding (default %(default)s)")
    load.add_argument("--image-format", choices=("jpeg", "png", "raw"), default="jpeg", help="how images travel (default %(default)s)")
    load.add_argument("--jpeg-quality", type=int, default=90, help="(default %(default)s)")
    load.add_argument("--all-modes", action="store_true", help="ask for all three command modes")
    load.add_argument("--timeout-s", type=float, default=30.0, help="per-request timeout, s (default %(default)s)")
    load.add_argument("--retries", type=int, default=0, help="503 retries honouring Retry-After (0: record every 503)")
    load.add_argument("--api-key", default=None, help="bearer token (or RESWORLD_API_KEY)")
    load.add_argument("--allow-remote", action="store_true", help="allow a non-loopback target")
    load.add_argument("--seed", type=int, default=0, help="seed of the arrival process (default %(default)s)")

    scenes = parser.add_argument_group("scenes (pre-rendered, not measured)")
    scenes.add_argument("--scene-frames", type=int, default=36, help="frames per scene; sessions loop their scene (default %(default)s)")
    scenes.add_argument("--max-scenes", type=int, default=None, help="render at most this many scenes (sessions share them)")
    scenes.add_argument("--world-seed", type=int, default=0, help="scene i is seeded (world seed, i) (default %(default)s)")

    measure = parser.add_argument_group("measurement")
    measure.add_argument("--warmup-s", type=float, default=2.0, help="excluded warm-up per level, s (default %(default)s)")
    measure.add_argument("--window-s", type=float, default=3.0, help="time window, s (default %(default)s)")
    measure.add_argument("--window-count", type=int, default=None, help="count windows: replies per window (instead of --window-s)")
    measure.add_argument("--stability", type=float, default=10.0,
                         help="stability threshold in percent, 0 < x < 100: max / min - 1 of the last windows (default %(default)s)")
    measure.add_argument("--soak", action="store_true",
                         help="run each level for its whole share of --max-duration-s: no stability stop, a p50/p99 timeline, "
                         "the server's RSS and its slope")
    measure.add_argument("--server-pid", type=int, default=None,
                         help="soak/open loop: read the server's RSS from /proc/PID/status (same machine)")
    measure.add_argument("--rss-interval-s", type=float, default=5.0, help="RSS sampling period, s (default %(default)s)")
    measure.add_argument("--stable-windows", type=int, default=3, help="windows the stability rule looks at (default %(default)s)")
    measure.add_argument("--max-windows", type=int, default=10, help="windows per level at most (default %(default)s)")
    measure.add_argument("--max-requests", type=int, default=20_000, help="hard cap on requests over the whole run (default %(default)s)")
    measure.add_argument("--max-duration-s", type=float, default=600.0,
                         help="hard cap on the run's time in s, warm-ups included; the levels still to run share what is "
                         "left equally (default %(default)s)")

    out = parser.add_argument_group("output")
    out.add_argument("--json", default=None, metavar="FILE", help="write the run (config, levels, windows) as JSON")
    out.add_argument("--csv", default=None, metavar="FILE", help="write one row per level as CSV")
    out.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def run(args: argparse.Namespace) -> int:
    import os

    from clients.sdk import APIError, ResWorldError

    from . import report
    from .runner import LoadConfig, run as run_load

    try:
        cfg = LoadConfig(
            url=args.url,
            concurrency=args.concurrency,
            request_rates=args.request_rate or (),
            open_loop_rates=args.open_loop or (),
            sessions=args.sessions,
            arrival=args.arrival,
            frame_rate_hz=args.frame_rate_hz,
            transport=args.transport,
            encoding=args.encoding,
            image_format=args.image_format,
            jpeg_quality=args.jpeg_quality,
            scene_frames=args.scene_frames,
            max_scenes=args.max_scenes,
            world_seed=args.world_seed,
            warmup_s=args.warmup_s,
            window_s=args.window_s,
            window_count=args.window_count,
            stability_pct=args.stability,
            stable_windows=args.stable_windows,
            max_windows=args.max_windows,
            max_requests=args.max_requests,
            max_duration_s=args.max_duration_s,
            max_backlog=args.max_backlog,
            timeout_s=args.timeout_s,
            retries=args.retries,
            api_key=args.api_key or os.environ.get("RESWORLD_API_KEY") or None,
            allow_remote=args.allow_remote,
            all_modes=args.all_modes,
            seed=args.seed,
            soak=args.soak,
            server_pid=args.server_pid,
            rss_interval_s=args.rss_interval_s,
        )
    except ValueError as exc:
        print(f"resworld loadtest: {exc}", file=sys.stderr)
        return 2
    progress = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    try:
        result = run_load(cfg, progress)
    except ValueError as exc:  # refused target, camera mismatch
        print(f"resworld loadtest: {exc}", file=sys.stderr)
        return 2
    except (APIError, ResWorldError, TimeoutError, OSError) as exc:
        print(f"resworld loadtest: cannot reach or use {cfg.url}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # httpx transport errors before the run (connection refused)
        import httpx

        if isinstance(exc, httpx.HTTPError):
            print(f"resworld loadtest: cannot reach {cfg.url}: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
        raise
    print(report.table(result))
    report.write(result, args.json, args.csv)
    failed = any(level.summary is None or level.summary.ok == 0 for level in result.levels)
    return 1 if failed or not result.levels else 0
