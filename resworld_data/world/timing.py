"""Time scene generation and rendering: ``python -m resworld_data.world.timing``.

Prints a fixed-width table (median and p90 over the timed frames, warm-up excluded)
and, with ``--json``, the same numbers as JSON. The numbers in
``docs/synthetic-world.md`` come from this script.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from .config import WORLD_PRESETS, RenderConfig, WorldConfig
from .scene import Scene

SIZES = ((96, 256), (256, 704))


def measure(seed: int = 0, frames: int = 20, sizes: tuple[tuple[int, int], ...] = SIZES,
            world: WorldConfig | None = None) -> dict:
    """Seconds for ``Scene.generate`` and per-frame render / full-frame times per size."""
    start = time.perf_counter()
    scene = Scene.generate(seed, world)
    out: dict = {"generate_s": time.perf_counter() - start, "sizes": {}}
    ticks = scene.frame_ticks("keyframe")
    for h, w in sizes:
        cfg = RenderConfig(height=h, width=w)
        renderer = scene.renderer(cfg)
        scene.frame(0, render=cfg)  # warm-up
        render_s, frame_s = [], []
        for i in range(frames):
            tick = int(ticks[(i + 1) % len(ticks)])
            pose, boxes = scene.ego_to_global(tick), scene.boxes_at(tick)
            t0 = time.perf_counter()
            renderer.render(pose, boxes)
            t1 = time.perf_counter()
            scene.frame_at_tick(tick, render=cfg)
            t2 = time.perf_counter()
            render_s.append(t1 - t0)
            frame_s.append(t2 - t1)
        out["sizes"][f"6x{h}x{w}"] = {
            "render_median_ms": 1e3 * float(np.median(render_s)),
            "render_p90_ms": 1e3 * float(np.percentile(render_s, 90)),
            "frame_median_ms": 1e3 * float(np.median(frame_s)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m resworld_data.world.timing", description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--json", action="store_true", help="also print the numbers as JSON")
    parser.add_argument("--world", choices=sorted(WORLD_PRESETS), default="default",
                        help="default: WorldConfig(); dynamic: WorldConfig.dynamic() (scenario events)")
    parser.add_argument("--generate-only", action="store_true", help="time Scene.generate only (no frames)")
    args = parser.parse_args(argv)
    result = measure(args.seed, args.frames, () if args.generate_only else SIZES, WORLD_PRESETS[args.world]())
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, numpy {np.__version__}")
    print(f"Scene.generate ({args.world} world, 20 s): {result['generate_s']:.2f} s")
    print(f"{'images':<12}{'render med ms':>15}{'render p90 ms':>15}{'frame med ms':>15}")
    for name, r in result["sizes"].items():
        print(f"{name:<12}{r['render_median_ms']:>15.1f}{r['render_p90_ms']:>15.1f}{r['frame_median_ms']:>15.1f}")
    if args.json:
        print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
