"""``resworld model-info``: entry and parameter counts of a config, per top-level prefix.

Users compare a checkpoint against these numbers before converting it.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

from model.config import CONFIGS, get_config
from model.network import ResWorld


def model_info(name: str) -> dict:
    model = ResWorld(get_config(name))
    entries: Counter[str] = Counter()
    params: Counter[str] = Counter()
    for key in model.state_dict():
        entries[key.split(".")[0]] += 1
    for key, p in model.named_parameters():
        params[key.split(".")[0]] += p.numel()
    return {
        "config": name,
        "state_dict_entries": sum(entries.values()),
        "parameters": sum(params.values()),
        "prefixes": {k: {"entries": entries[k], "parameters": params[k]} for k in entries},
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="tiny", choices=sorted(CONFIGS))
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    info = model_info(args.config)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{'prefix':<28} {'entries':>8} {'parameters':>12}")
    for prefix, row in info["prefixes"].items():
        print(f"{prefix:<28} {row['entries']:>8} {row['parameters']:>12,}")
    print(f"{'total':<28} {info['state_dict_entries']:>8} {info['parameters']:>12,}")
    return 0
