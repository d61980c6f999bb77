"""``resworld example-request``: a ready-to-send ``POST /v1/plan`` body from the synthetic world.

    resworld example-request --out frame.json
    curl -s -X POST http://127.0.0.1:8000/v1/plan -H 'Content-Type: application/json' --data @frame.json

Renders one frame of a seeded synthetic scene at the model's input size and writes
it as JSON (base64 images) or msgpack (raw image bytes).
"""

from __future__ import annotations

import argparse

import msgpack

from clients.sdk.frames import frame_from_world
from clients.world import RenderConfig, Scene
from service.schemas import PlanRequest


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="file to write the request body to")
    parser.add_argument("--format", choices=["json", "msgpack"], default="json")
    parser.add_argument("--session-id", default="car-1")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--frame", type=int, default=10, help="keyframe index in the scene")
    parser.add_argument("--height", type=int, default=96, help="model input height (GET /v1/model)")
    parser.add_argument("--width", type=int, default=256, help="model input width")


def run(args: argparse.Namespace) -> int:
    scene = Scene.generate(seed=args.seed)
    frame = scene.frame(args.frame, render=RenderConfig(height=args.height, width=args.width))
    request = PlanRequest(frames=[frame_from_world(frame, session_id=args.session_id)])
    if args.format == "json":
        body = request.model_dump_json().encode()
    else:
        body = msgpack.packb(request.model_dump(), use_bin_type=True)
    with open(args.out, "wb") as handle:
        handle.write(body)
    print(f"wrote {args.out}: session {args.session_id!r}, t = {frame.timestamp:.1f} s, command {frame.command}")
    return 0
