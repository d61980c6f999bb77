"""``resworld example-request``: a ready-to-send ``POST /v1/plan`` body from the synthetic world.

    resworld example-request --out /tmp/frame.json
    curl -s -X POST http://127.0.0.1:8000/plan -H 'Content-Type: application/json' --data @/tmp/frame.json
    resworld example-request --after /tmp/frame.json --out /tmp/next.json     # the same session's next frame

Renders one keyframe of a seeded synthetic scene at the model's input size and writes
it as JSON (base64 images) or msgpack (raw image bytes). ``--after`` reads a body
written before and writes the keyframe 0.5 s after it, same session (and scene, with
the same ``--seed``), so a
session can be continued by hand: the service refuses a timestamp that is not newer
than the session's last one (409).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import msgpack

from clients.sdk.frames import frame_from_world
from resworld_data.world import KEYFRAME_INTERVAL_S, RenderConfig, Scene
from service.schemas import PlanRequest

DEFAULT_FRAME = 30  # t = 15 s of scene 0: the car drives at about 7 m/s (at 5 s it waits at a red light)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="frame.json", help="file to write the body to (default: %(default)s in the current directory)")
    parser.add_argument("--format", choices=["json", "msgpack"], default="json")
    parser.add_argument("--session-id", default=None, help="session id (default car-1, or the --after body's)")
    parser.add_argument("--seed", type=int, default=None, help="scene seed (default 0, or the --after body's)")
    parser.add_argument("--frame", type=int, default=None, help=f"keyframe index in the scene (default {DEFAULT_FRAME})")
    parser.add_argument("--after", default=None, metavar="BODY",
                        help="write the keyframe after the one in this earlier body, same session (give the same --seed)")
    parser.add_argument("--height", type=int, default=96, help="model input height (GET /v1/model)")
    parser.add_argument("--width", type=int, default=256, help="model input width")


def read_body(path: str | Path) -> dict:
    """A body written by this command (JSON or msgpack) as plain data."""
    raw = Path(path).read_bytes()
    try:
        return json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return msgpack.unpackb(raw, raw=False)


def run(args: argparse.Namespace) -> int:
    seed, session, index = 0, "car-1", DEFAULT_FRAME
    if args.after is not None:
        try:
            previous = read_body(args.after)["frames"][-1]
        except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
            print(f"resworld example-request: --after {args.after}: not a body this command wrote ({exc})", file=sys.stderr)
            return 2
        session = previous["session_id"]
        index = int(round(float(previous["timestamp"]) / KEYFRAME_INTERVAL_S)) + 1
    seed = args.seed if args.seed is not None else seed
    session = args.session_id or session
    index = args.frame if args.frame is not None else index
    scene = Scene.generate(seed=seed)
    if not 0 <= index < scene.num_frames():
        print(f"resworld example-request: --frame must be in 0..{scene.num_frames() - 1}, got {index}", file=sys.stderr)
        return 2
    frame = scene.frame(index, render=RenderConfig(height=args.height, width=args.width))
    request = PlanRequest(frames=[frame_from_world(frame, session_id=session)])
    if args.format == "json":
        body = request.model_dump_json().encode()
    else:
        body = msgpack.packb(request.model_dump(), use_bin_type=True)
    Path(args.out).write_bytes(body)
    print(f"wrote {args.out}: session {session!r}, keyframe {index}, t = {frame.timestamp:.1f} s, command {frame.command}")
    return 0
