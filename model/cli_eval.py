"""``resworld eval``: open-loop L2 / collision of a checkpoint or exported model directory.

Runs a ``.safetensors`` checkpoint in PyTorch, or a directory with ``manifest.json``
through onnxruntime (no torch needed then), and writes the table as JSON and
Markdown: the model's final trajectory (``model``), its prior trajectory (``prior``,
so the refinement's gain is in every table) and the constant-velocity, ego-status MLP
and stationary baselines.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    model = parser.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", type=Path, help="a .safetensors checkpoint, run in PyTorch")
    model.add_argument("--model-dir", type=Path, help="an exported model directory (manifest.json), run through onnxruntime")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", action="append",
                        help="synthetic dataset directory; repeat it (e.g. one held-out seed each) for a line per dataset and all of them pooled")
    source.add_argument("--nuscenes", metavar="DATAROOT", help="a nuScenes tree: L2 on one scene, inputs as the released pipeline builds them")
    parser.add_argument("--nuscenes-version", default="v1.0-mini", help="nuScenes table directory (default %(default)s)")
    parser.add_argument("--scene", default=None, help="nuScenes scene name (with --nuscenes)")
    parser.add_argument("--can-bus-dir", default=None, help="CAN-bus expansion directory (default <dataroot>/can_bus)")
    parser.add_argument("--max-frames", type=int, default=None, help="only the scene's first N samples")
    parser.add_argument("--compare", default=None, metavar="REPLAY_JSON",
                        help="a `resworld replay-nuscenes --json` file: report the largest distance between its plans and these")
    parser.add_argument("--split", default="val", help="train, val or all")
    parser.add_argument("--json", default=None, help="write the result here")
    parser.add_argument("--markdown", default=None, help="write the Markdown table here")
    parser.add_argument("--ego-mlp", default="shipped", metavar="NPZ",
                        help="the ego-status-only MLP baseline's weights (default: the shipped weights/ego_mlp.npz; none: no such row)")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0 = default)")


def run(args: argparse.Namespace) -> int:
    from resworld_data.world import SynthDataset
    from resworld_data.samples import SampleTable
    from model.evaluate import evaluate_groups, load_planner, markdown_groups, markdown_table

    import sys

    if args.checkpoint is not None and not args.checkpoint.is_file():
        print(f"resworld eval: --checkpoint {args.checkpoint}: no such file", file=sys.stderr)
        return 2
    if args.model_dir is not None and not (args.model_dir / "manifest.json").is_file():
        print(f"resworld eval: --model-dir {args.model_dir}: no manifest.json (an exported model directory)", file=sys.stderr)
        return 2
    if args.data is not None and len(set(args.data)) != len(args.data):
        print(f"resworld eval: --data names a dataset twice: {args.data}", file=sys.stderr)
        return 2
    try:
        baselines = _baselines(args.ego_mlp)
    except (OSError, ValueError) as exc:  # a missing file, resworld_data.ego_mlp.EgoMLPFormatError
        print(f"resworld eval: --ego-mlp: {exc}", file=sys.stderr)
        return 2
    planner, config = load_planner(args.checkpoint or args.model_dir, args.threads)
    if args.nuscenes is not None:
        return _run_nuscenes(args, planner, config)
    split = None if args.split == "all" else args.split
    groups = {
        data: SampleTable(SynthDataset(data), split, config["num_frames"] - 1, require_future=True,
                          wrap_yaw=config.get("can_bus_wrap_yaw", True), can_bus_rotation=config.get("can_bus_rotation", "quaternion"))
        for data in args.data
    }  # fmt: skip
    result = evaluate_groups(planner, groups, args.batch_size, baselines)
    if len(groups) == 1:  # one dataset: its result, as before
        result = result["pooled"]
        table = markdown_table(result)
    else:
        table = markdown_groups(result)
    print(table)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    return 0


def _baselines(ego_mlp: str) -> dict:
    """The baselines beside constant velocity and stationary: the ego MLP unless ``none``."""
    if ego_mlp == "none":
        return {}
    from resworld_data.ego_mlp import EgoMLP

    model = EgoMLP.load(None if ego_mlp == "shipped" else ego_mlp)
    return {"ego_mlp": lambda sample: model.plan(sample["can_bus"], int(sample["command"]))}


def _run_nuscenes(args: argparse.Namespace, planner, config) -> int:
    import sys

    from resworld_data.nuscenes import NuScenesFormatError, NuScenesTables
    from resworld_data.nuscenes.samples import released_samples
    from model.evaluate import evaluate_logged

    if args.scene is None:
        print("resworld eval: --nuscenes needs --scene", file=sys.stderr)
        return 2
    try:
        samples = released_samples(NuScenesTables(args.nuscenes, args.nuscenes_version), args.scene, config, args.can_bus_dir, args.max_frames)
    except (NuScenesFormatError, ValueError) as exc:
        print(f"resworld eval: {exc}", file=sys.stderr)
        return 2
    reference = None
    if args.compare:
        replayed = {f["sample_token"]: f["final_waypoints"] for f in json.loads(Path(args.compare).read_text())["frames"]}
        missing = [s["sample_token"] for s in samples if s["sample_token"] not in replayed]
        if missing:
            print(f"resworld eval: {args.compare} has no plan for sample {missing[0]}", file=sys.stderr)
            return 2
        reference = [replayed[s["sample_token"]] for s in samples]
    result = evaluate_logged(planner, samples, args.batch_size, reference)
    mean = result["mean_l2"]
    if mean is None:
        print(f"mean L2: - (no sample of the {len(samples)} has all 6 future steps)")
    else:
        print(f"mean L2 over {result['scored_frames']} of {len(samples)} samples: 1s {mean['1s']:.3f} m, "
              f"2s {mean['2s']:.3f} m, 3s {mean['3s']:.3f} m, avg {mean['avg']:.3f} m")
    if reference is not None:
        print(f"largest distance to the plans of {args.compare}: {result['max_abs_diff_to_reference_m']:.3g} m")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0
