"""``resworld synth``: generate a synthetic driving dataset (no torch needed).

Also the one definition of ``--frame-rate-hz``, the frame rate of a synthetic stream,
which every subcommand that renders the world takes with the same spelling and values.
"""

from __future__ import annotations

import argparse
import sys
import time

from .config import WORLD_PRESETS, RenderConfig, WorldConfig
from .dataset import IMAGE_EXTENSIONS, default_frames_per_scene, write_dataset

# --frame-rate-hz -> the world's stream (config.RATES): keyframes every 0.5 s, or every 1/12 s tick
STREAM_BY_FRAME_RATE_HZ: dict[float, str] = {2.0: "keyframe", 12.0: "12hz"}


def frame_rate_hz(text: str) -> float:
    """argparse type of ``--frame-rate-hz``: 2 or 12 (the rates the world renders)."""
    try:
        rate = float(text)
    except ValueError:
        rate = None
    if rate not in STREAM_BY_FRAME_RATE_HZ:
        raise argparse.ArgumentTypeError(f"expected 2 (keyframes, every 0.5 s) or 12 (every 1/12 s), got {text!r}")
    return rate


def stream_name(rate_hz: float) -> str:
    """The world's stream name (``Scene.frames``, ``write_dataset``) for a ``--frame-rate-hz`` value."""
    return STREAM_BY_FRAME_RATE_HZ[rate_hz]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenes", type=int, required=True, help="number of scenes to generate")
    parser.add_argument("--seed", type=int, required=True, help="dataset seed; scene i uses seed (SEED, i)")
    parser.add_argument("--out", required=True, help="output directory (created if missing)")
    parser.add_argument("--frames-per-scene", type=int, default=None,
                        help="frames per scene at --frame-rate-hz (default 40 at 2 Hz, or 240 at 12 Hz: about 20 s)")
    parser.add_argument("--height", type=int, default=RenderConfig.height, help="image height in pixels")
    parser.add_argument("--width", type=int, default=RenderConfig.width, help="image width in pixels")
    parser.add_argument("--image-format", choices=sorted(IMAGE_EXTENSIONS), default="png")
    parser.add_argument("--jpeg-quality", type=int, default=92)
    parser.add_argument("--frame-rate-hz", type=frame_rate_hz, default=2.0, metavar="{2,12}",
                        help="2: a keyframe every 0.5 s; 12: every 1/12 s of the same scenes (default 2)")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="share of scenes (the last ones) in val")
    parser.add_argument("--no-depth", action="store_true", help="do not write depth maps")
    parser.add_argument("--world", choices=sorted(WORLD_PRESETS), default="default",
                        help="default: WorldConfig(); dynamic: WorldConfig.dynamic(), with crossing pedestrians, "
                             "pull-outs, cut-ins and hard-braking leaders (docs/synthetic-world.md)")
    parser.add_argument("--quiet", action="store_true")


def _summary(shares: dict) -> str:
    """One line: each event's share of the frames written in which it is active."""
    parts = ", ".join(f"{k} {100 * v:.1f}%" for k, v in shares["active_share"].items())
    return f"events active in frames: {parts} (of {shares['frames']} frames)"


def run(args: argparse.Namespace) -> int:
    if args.scenes < 1:
        print("resworld synth: --scenes must be >= 1", file=sys.stderr)
        return 2
    if args.frames_per_scene is not None and args.frames_per_scene < 1:
        print("resworld synth: --frames-per-scene must be >= 1", file=sys.stderr)
        return 2
    try:
        render = RenderConfig(height=args.height, width=args.width)
    except ValueError as exc:
        print(f"resworld synth: {exc}", file=sys.stderr)
        return 2
    rate = stream_name(args.frame_rate_hz)
    frames = args.frames_per_scene or default_frames_per_scene(rate)
    start = time.perf_counter()
    log = None if args.quiet else (lambda line: print(f"[{time.perf_counter() - start:7.1f}s] {line}", flush=True))
    world: WorldConfig = WORLD_PRESETS[args.world]()
    index = write_dataset(
        args.out, args.scenes, args.seed, frames_per_scene=frames, rate=rate, render=render,
        world=world, image_format=args.image_format, jpeg_quality=args.jpeg_quality,
        val_fraction=args.val_fraction, write_depth=not args.no_depth, progress=log,
    )
    if not args.quiet:
        print(f"wrote {args.scenes} scenes x {frames} frames ({args.frame_rate_hz:g} Hz, {args.height}x{args.width}, "
              f"{args.image_format}) to {args.out} in {time.perf_counter() - start:.1f}s")
        if "event_shares" in index:
            print(_summary(index["event_shares"]))
    return 0
