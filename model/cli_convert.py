"""``resworld convert-checkpoint``: an authors' ``.pth`` to our safetensors file."""

from __future__ import annotations

import argparse
import sys

from model.checkpoint import CheckpointError, convert_authors_checkpoint
from model.config import CONFIGS, get_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", help="authors' checkpoint (.pth, tensors-only pickle)")
    parser.add_argument("dst", help="output .safetensors")
    parser.add_argument("--config", default="official", choices=sorted(CONFIGS))
    parser.add_argument("--allow-partial", action="store_true", help="write even if keys are missing or mis-shaped")


def run(args: argparse.Namespace) -> int:
    try:
        report = convert_authors_checkpoint(args.src, args.dst, get_config(args.config), args.allow_partial)
    except CheckpointError as exc:
        print(f"resworld convert-checkpoint: {exc}", file=sys.stderr)
        return 1
    for line in report.lines():
        print(line)
    print(f"wrote {args.dst} ({'complete' if report.ok else 'PARTIAL'})")
    return 0
