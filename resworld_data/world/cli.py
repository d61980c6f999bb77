"""``resworld synth``: generate a synthetic driving dataset (no torch needed)."""

from __future__ import annotations

import argparse
import sys
import time

from .config import RATES, RenderConfig, WorldConfig
from .dataset import IMAGE_EXTENSIONS, default_frames_per_scene, write_dataset


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenes", type=int, required=True, help="number of scenes to generate")
    parser.add_argument("--seed", type=int, required=True, help="dataset seed; scene i uses seed (SEED, i)")
    parser.add_argument("--out", required=True, help="output directory (created if missing)")
    parser.add_argument("--frames-per-scene", type=int, default=None,
                        help="frames per scene at --rate (default 40 keyframes, or 240 frames at 12 Hz: about 20 s)")
    parser.add_argument("--height", type=int, default=RenderConfig.height, help="image height in pixels")
    parser.add_argument("--width", type=int, default=RenderConfig.width, help="image width in pixels")
    parser.add_argument("--image-format", choices=sorted(IMAGE_EXTENSIONS), default="png")
    parser.add_argument("--jpeg-quality", type=int, default=92)
    parser.add_argument("--rate", choices=RATES, default="keyframe",
                        help="keyframe: a frame every 0.5 s; 12hz: every 1/12 s of the same scenes")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="share of scenes (the last ones) in val")
    parser.add_argument("--no-depth", action="store_true", help="do not write depth maps")
    parser.add_argument("--quiet", action="store_true")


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
    frames = args.frames_per_scene or default_frames_per_scene(args.rate)
    start = time.perf_counter()
    log = None if args.quiet else (lambda line: print(f"[{time.perf_counter() - start:7.1f}s] {line}", flush=True))
    write_dataset(
        args.out, args.scenes, args.seed, frames_per_scene=frames, rate=args.rate, render=render,
        world=WorldConfig(), image_format=args.image_format, jpeg_quality=args.jpeg_quality,
        val_fraction=args.val_fraction, write_depth=not args.no_depth, progress=log,
    )
    if not args.quiet:
        print(f"wrote {args.scenes} scenes x {frames} frames ({args.rate}, {args.height}x{args.width}, "
              f"{args.image_format}) to {args.out} in {time.perf_counter() - start:.1f}s")
    return 0
