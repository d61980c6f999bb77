"""The ``resworld`` command line.

Each subcommand lives beside the code it drives, in a module that defines
``add_arguments(parser)`` and ``run(args) -> int``. Only the chosen subcommand's
module is imported, so ``resworld serve`` never imports torch.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "model-info": ("model.cli_info", "state_dict entry and parameter counts of a config"),
    "convert-checkpoint": ("model.cli_convert", "convert an authors' .pth checkpoint to safetensors"),
    "train": ("model.cli_train", "train on the synthetic world (optionally generating it first)"),
    "ablation": ("model.cli_ablation", "train and evaluate the paper's ablation variants side by side"),
    "eval": ("model.cli_eval", "open-loop L2 and collision rate of a checkpoint or exported model"),
    "train-ego-mlp": ("model.cli_ego_mlp", "train the ego-status-only MLP baseline (no cameras) on synthetic scenes"),
    "export": ("export.cli", "export a model to ONNX stage graphs with a manifest"),
    "quantize": ("export.quantize", "write an int8 (static QDQ) copy of an export, calibrated on synthetic frames"),
    "synth": ("resworld_data.world.cli", "generate a synthetic driving dataset"),
    "serve": ("service.cli", "serve an exported model over HTTP and websocket"),
    "fleet": ("resworld_fleet.supervisor", "run a store, N replicas and a session-hashing nginx router on this machine"),
    "demo": ("clients.demo", "serve the shipped model, stream synthetic scenes to it live, print the viewer URL"),
    "example-request": ("clients.example", "write a POST /v1/plan body for one synthetic frame"),
    "loadtest": ("clients.loadtest.cli", "perf_analyzer-style load test of a running service"),
    "replay-nuscenes": ("clients.replay.cli", "stream a nuScenes scene to the service and report L2"),
    "record": ("clients.record", "record a session's watch stream to an MCAP file for Foxglove Studio"),
    "drive": ("resworld_drive.cli", "drive the served planner and its baselines closed loop; NAVSIM PDMS, Bench2Drive DS"),
    "bench": ("bench.cli", "run the benchmark suite (docs/BENCHMARKS.md), or `bench soak` / `bench fleet` (docs/SOAK.md, docs/FLEET.md)"),
}


def _top_parser() -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<20} {text}" for name, (_, text) in SUBCOMMANDS.items())
    return argparse.ArgumentParser(
        prog="resworld",
        description="ResWorld Serve: export, serve and load-test the ResWorld planner.",
        epilog=f"subcommands:\n{lines}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def main(argv: list[str] | None = None) -> int:
    # OpenMP threads that spin while idle collapse throughput (10x measured) as soon as
    # another process shares the cores; sleeping waits cost nothing on a quiet machine.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        parser = _top_parser()
        if argv and argv[0] not in ("-h", "--help"):
            parser.print_usage(sys.stderr)
            print(f"resworld: unknown subcommand {argv[0]!r}", file=sys.stderr)
            return 2
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    module_name, text = SUBCOMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"resworld {name}", description=text)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
