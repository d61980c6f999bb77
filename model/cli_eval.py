"""``resworld eval``: open-loop L2 / collision of a checkpoint or exported model directory.

Runs a ``.safetensors`` checkpoint in PyTorch, or a directory with ``manifest.json``
through onnxruntime (no torch needed then), plus the constant-velocity and
stationary baselines, and writes the table as JSON and Markdown.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="checkpoint (.safetensors) or exported model directory")
    parser.add_argument("--data", required=True, help="synthetic dataset directory")
    parser.add_argument("--split", default="val", help="train, val or all")
    parser.add_argument("--json", default=None, help="write the result here")
    parser.add_argument("--markdown", default=None, help="write the Markdown table here")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0 = default)")


def run(args: argparse.Namespace) -> int:
    from clients.world import SynthDataset
    from model.data import SampleTable
    from model.evaluate import evaluate, load_planner, markdown_table

    planner, config = load_planner(args.model, args.threads)
    dataset = SynthDataset(args.data)
    split = None if args.split == "all" else args.split
    samples = SampleTable(dataset, split, config["num_frames"] - 1, require_future=True, wrap_yaw=config.get("can_bus_wrap_yaw", True))
    result = evaluate(planner, samples, args.batch_size)
    table = markdown_table(result)
    print(table)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    return 0
