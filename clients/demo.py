"""``resworld demo``: the service on the shipped model, synthetic scenes streamed to it in real time, the viewer.

Starts ``resworld serve`` (:class:`resworld_fleet.process.ServerProcess`) on ``--model-dir``
(the shipped export, ``weights/tiny-export``, by default; another directory that holds no
model yet is exported first from ``--checkpoint``), then drives synthetic scenes
(``resworld_data.world``) through it at their own clock, one session per scene, in a loop,
and prints the viewer URL. The frames go only to the server it started: another server
already on ``--port`` is an error, not a target. Ctrl-C stops the stream and the server.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import sys
import time
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODEL_DIR = ROOT / "weights" / "tiny-export"
DEFAULT_CHECKPOINT = ROOT / "weights" / "tiny.safetensors"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from resworld_data.world.cli import frame_rate_hz

    parser.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR, help="exported model (exported here first if missing)")
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="checkpoint to export when --model-dir has no model")
    parser.add_argument("--port", type=int, default=8000, help="port the service listens on (127.0.0.1)")
    parser.add_argument("--scenes", type=int, default=3, help="distinct synthetic scenes, streamed one after another in a loop")
    parser.add_argument("--frame-rate-hz", type=frame_rate_hz, default=2.0, metavar="{2,12}", help="frame rate of the stream (default 2)")
    parser.add_argument("--duration-s", type=float, default=20.0, help="length of each scene")
    parser.add_argument("--loops", type=int, default=0, help="passes over the scenes (0: until Ctrl-C)")


def ensure_export(model_dir: Path, checkpoint: Path, log: Callable[[str], None] = print) -> None:
    """Export the tiny model to ``model_dir`` unless it already holds one (the Makefile's ``export`` target)."""
    if (model_dir / "manifest.json").is_file():
        return
    from export import cli as export_cli

    parser = argparse.ArgumentParser()
    export_cli.add_arguments(parser)
    if checkpoint.is_file():
        argv = ["--checkpoint", str(checkpoint), "--out", str(model_dir)]
    else:
        log(f"no {checkpoint}: exporting a seeded random-init tiny model (GET /v1/model says trained: false)")
        argv = ["--config", "tiny", "--random-init", "--seed", "0", "--out", str(model_dir)]
    code = export_cli.run(parser.parse_args(argv))
    if code:
        raise SystemExit(f"export to {model_dir} failed ({code})")


def stream_scenes(
    url: str,
    scenes: int,
    frame_rate_hz: float,
    duration_s: float,
    loops: int = 0,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
    log: Callable[[str], None] = print,
) -> int:
    """Send every frame of ``scenes`` synthetic scenes at their own pace, all scenes together; returns the frames sent.

    Scene ``i`` is session ``demo-i``. The scenes play side by side: one schedule merges
    their frames by time since the pass began, so every session has frames from the first
    second (a viewer opened on any of them shows one at once). Each pass over a scene
    starts with ``reset`` so its clock may restart. ``sleep`` and ``clock`` pace the frames
    (tests pass their own).
    """
    from clients import ResWorldClient
    from clients.sdk import frame_from_world
    from resworld_data.world import RenderConfig, Scene
    from resworld_data.world.cli import stream_name

    def schedule(i: int, scene: Scene):
        first_t = None
        for frame in scene.frames(stream_name(frame_rate_hz), render=render):
            first_t = frame.timestamp if first_t is None else first_t
            yield frame.timestamp - first_t, i, frame

    with ResWorldClient(url) as client:
        model = client.model()
        render = RenderConfig(height=model.image_height, width=model.image_width)
        worlds = [Scene.generate(seed=(7, i), duration_s=duration_s) for i in range(scenes)]
        sent = 0
        for lap in itertools.count() if loops <= 0 else range(loops):
            start = clock()
            for offset, i, frame in heapq.merge(*(schedule(i, w) for i, w in enumerate(worlds)), key=lambda item: item[:2]):
                wait = start + offset - clock()
                if wait > 0:
                    sleep(wait)
                session = f"demo-{i}"
                reply = client.plan(frame_from_world(frame, session_id=session, reset=frame.index == 0))
                sent += 1
                if frame.index == 0:
                    log(f"pass {lap + 1}, {session}: {reply.command}, {reply.timing.total_ms:.1f} ms per frame")
        return sent


def run(args: argparse.Namespace) -> int:
    from resworld_fleet.process import ServerProcess

    if args.scenes < 1:
        print("resworld demo: --scenes must be >= 1", file=sys.stderr)
        return 2
    ensure_export(args.model_dir, args.checkpoint)
    server = ServerProcess(args.model_dir, port=args.port)
    try:
        server.__enter__()
    except (RuntimeError, TimeoutError) as exc:  # the port is someone else's, or the server did not come up
        print(f"resworld demo: --port {args.port}: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"viewer: {server.url}/viewer?session_id=demo-0   (sessions demo-0 .. demo-{args.scenes - 1}; Ctrl-C stops)", flush=True)
        stream_scenes(server.url, args.scenes, args.frame_rate_hz, args.duration_s, args.loops)
    except KeyboardInterrupt:
        print("\nstopped", file=sys.stderr)
    finally:
        server.__exit__(None, None, None)
    return 0


__all__ = ["add_arguments", "ensure_export", "run", "stream_scenes"]
