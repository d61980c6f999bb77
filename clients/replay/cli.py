"""``resworld replay-nuscenes``: stream a nuScenes scene to the service and report L2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from clients.sdk.client import DEFAULT_URL

    parser.add_argument("--dataroot", required=True, help="nuScenes root (holds <nuscenes-version>/, samples/, can_bus/)")
    parser.add_argument("--nuscenes-version", default="v1.0-mini", help="table directory under the root (default %(default)s)")
    parser.add_argument("--scene", default=None, help="scene name, e.g. scene-0061 (omit to list the scenes)")
    parser.add_argument("--url", default=DEFAULT_URL, help="service base URL (default %(default)s)")
    parser.add_argument("--can-bus-dir", default=None, help="CAN-bus expansion directory (default <dataroot>/can_bus)")
    parser.add_argument("--transport", choices=("http", "ws"), default="http")
    parser.add_argument("--encoding", choices=("json", "msgpack"), default="json")
    parser.add_argument("--image-format", choices=("jpeg", "png", "raw"), default="png",
                        help="how the resized images travel (default %(default)s; png and raw are lossless, "
                        "jpeg (q95) moves pixels by a few grey levels, docs/clients.md)")
    parser.add_argument("--max-frames", type=int, default=None, help="replay only the first N samples")
    parser.add_argument("--api-key", default=None, help="bearer token (or RESWORLD_API_KEY)")
    parser.add_argument("--timeout-s", type=float, default=60.0, help="per-request timeout, s (default %(default)s)")
    parser.add_argument("--keep-session", action="store_true", help="do not DELETE the session afterwards")
    parser.add_argument("--json", default=None, metavar="FILE", help="write per-frame plans, ground truth and L2 as JSON")


def _fmt(x: float | None) -> str:
    return "     -" if x is None else f"{x:6.3f}"


def run(args: argparse.Namespace) -> int:
    import os

    import httpx

    from clients.sdk import APIError, ResWorldClient

    from .nuscenes import replay
    from resworld_data.nuscenes import NuScenesFormatError, NuScenesTables

    try:
        tables = NuScenesTables(args.dataroot, args.nuscenes_version)
    except NuScenesFormatError as exc:
        print(f"resworld replay-nuscenes: {exc}", file=sys.stderr)
        return 2
    if args.scene is None:
        print("\n".join(tables.scene_names()))
        return 0

    print(f"{'frame':>5} {'t s':>7} {'command':<9} {'L2@1s':>6} {'L2@2s':>6} {'L2@3s':>6} {'stand-ins':>9} {'srv ms':>8}")

    def show(s) -> None:
        l2 = s.l2 or {}
        print(f"{s.index:>5} {s.timestamp:>7.2f} {s.command:<9} {_fmt(l2.get('1s'))} {_fmt(l2.get('2s'))} {_fmt(l2.get('3s'))} "
              f"{s.stand_ins:>9} {s.total_ms:>8.1f}", flush=True)

    key = args.api_key or os.environ.get("RESWORLD_API_KEY") or None
    try:
        with ResWorldClient(args.url, api_key=key, timeout_s=args.timeout_s, encoding=args.encoding) as client:
            result = replay(client, tables, args.scene, args.transport, args.can_bus_dir, args.image_format,
                            args.max_frames, keep_session=args.keep_session, on_frame=show)
    except (NuScenesFormatError, ValueError) as exc:
        print(f"resworld replay-nuscenes: {exc}", file=sys.stderr)
        return 2
    except (APIError, httpx.HTTPError, OSError) as exc:
        print(f"resworld replay-nuscenes: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    mean = result.mean_l2()
    n = len(result.scored)
    if mean is None:
        print(f"mean L2: - (no sample of the {len(result.frames)} replayed has all {6} future steps)")
    else:
        print(f"mean L2 over {n} of {len(result.frames)} frames (full 3 s future): "
              f"1s {mean['1s']:.3f} m, 2s {mean['2s']:.3f} m, 3s {mean['3s']:.3f} m, avg {mean['avg']:.3f} m")
    if not result.model.get("trained", True):
        print("note: the served model is a random-init export; its L2 says nothing about the method")
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_dict(), indent=1) + "\n")
    return 0
