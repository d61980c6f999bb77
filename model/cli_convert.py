"""``resworld convert-checkpoint``: an authors' ``.pth`` to our safetensors file.

The written config records the released input conventions (CAN-bus [3:7] =
[w, w, w, w], yaw difference not wrapped) whichever config is named, so that the
export, the service and the evaluation build the inputs the checkpoint was trained on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from model.checkpoint import CheckpointError, convert_authors_checkpoint
from model.config import CONFIGS, ResWorldConfig, get_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", help="authors' checkpoint (.pth, tensors-only pickle)")
    parser.add_argument("dst", help="output .safetensors")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--config", default="official", choices=sorted(CONFIGS), help="named config (default %(default)s)")
    which.add_argument("--config-json", type=Path, default=None, metavar="FILE",
                       help="a ResWorldConfig as JSON instead (e.g. a reduced config with the released key layout)")
    parser.add_argument("--allow-partial", action="store_true", help="write even if keys are missing or mis-shaped")


def _config(args: argparse.Namespace) -> ResWorldConfig:
    if args.config_json is None:
        return get_config(args.config)
    try:
        return ResWorldConfig.from_json(args.config_json.read_text())
    except (OSError, ValueError, TypeError) as exc:
        raise CheckpointError(f"--config-json {args.config_json}: {exc}") from exc


def run(args: argparse.Namespace) -> int:
    try:
        report = convert_authors_checkpoint(args.src, args.dst, _config(args), args.allow_partial)
    except CheckpointError as exc:
        print(f"resworld convert-checkpoint: {exc}", file=sys.stderr)
        return 1
    for line in report.lines():
        print(line)
    print(f"wrote {args.dst} ({'complete' if report.ok else 'PARTIAL'})")
    return 0
