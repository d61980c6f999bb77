"""``resworld export``: a model to three ONNX stage graphs plus ``manifest.json``.

    resworld export --config tiny --random-init --seed 0 --out artifacts/tiny
    resworld export --checkpoint weights/official.safetensors --out artifacts/official   # the config it holds
    resworld export --config tiny --random-init --out artifacts/tiny-old --opset 14 --deform-op decomposed

Exit status: 0 on success; 1 when the export or its validation fails (typed error,
no manifest written); 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from export.patches import DEFORM_OPS

    parser.add_argument("--config", default=None, choices=["tiny", "official"],
                        help="named network config: needed with --random-init; with --checkpoint the one it holds is used "
                        "(given, it must match)")
    weights = parser.add_mutually_exclusive_group(required=True)
    weights.add_argument("--checkpoint", type=Path, help="safetensors checkpoint (config embedded in its metadata)")
    weights.add_argument("--random-init", action="store_true", help="export a seeded random-init model")
    parser.add_argument("--seed", type=int, default=0, help="random-init seed (also seeds the validation inputs)")
    parser.add_argument("--out", type=Path, required=True, help="output model directory")
    parser.add_argument("--opset", type=int, default=None, help="ONNX opset (default 18; < 18 uses the TorchScript exporter)")
    parser.add_argument(
        "--deform-op", choices=DEFORM_OPS, default="gridsample",
        help="deformable sampling: gridsample (standard ONNX, opset >= 16), custom (one ai.onnx.contrib node, "
        "needs onnxruntime-extensions), decomposed (Gather only, opset >= 14)",
    )  # fmt: skip
    parser.add_argument(
        "--temporal-mode", choices=["project", "warp"], default=None,
        help="history alignment (default: the config's; warp puts the BEV warp inside the head graph)",
    )  # fmt: skip
    parser.add_argument("--with-bev-future", action="store_true", help="also output B_future from the head graph")
    parser.add_argument(
        "--exporter", choices=["auto", "dynamo", "torchscript"], default="auto",
        help="torch.onnx exporter (auto: dynamo for opset >= 18, TorchScript below)",
    )  # fmt: skip


def _fail(code: int, message: str) -> int:
    print(f"resworld export: error: {message}", file=sys.stderr)
    return code


def run(args: argparse.Namespace) -> int:
    from export.exporter import DEFAULT_OPSET, check_arguments, export_model
    from resworld_runtime.manifest import sha256_file
    from export.validate import ExportError
    from model.config import get_config

    start = time.perf_counter()
    if args.checkpoint is not None:
        if not args.checkpoint.is_file():
            return _fail(2, f"--checkpoint {args.checkpoint}: no such file")
        try:
            from model.checkpoint import load_checkpoint
        except ImportError as exc:
            return _fail(2, f"checkpoint loading is unavailable (model.checkpoint: {exc})")
        try:
            cfg, model = load_checkpoint(args.checkpoint)
        except ValueError as exc:  # model.checkpoint.CheckpointError
            return _fail(2, str(exc))
        if args.config is not None and cfg.name != args.config:
            return _fail(2, f"--config {args.config} but {args.checkpoint} holds a {cfg.name!r} model")
        source, trained, file_sha = f"checkpoint {args.checkpoint.name}", True, sha256_file(args.checkpoint)
    else:
        if args.config is None:
            return _fail(2, "--config: required with --random-init (tiny or official)")
        cfg, model = get_config(args.config), None
        source, trained, file_sha = f"random-init seed {args.seed}", False, None

    if args.temporal_mode and args.temporal_mode != cfg.flags.temporal_mode:
        if model is not None:
            print(
                f"resworld export: warning: the checkpoint was trained with temporal mode {cfg.flags.temporal_mode!r}; "
                f"exporting it in {args.temporal_mode!r} changes its outputs",
                file=sys.stderr,
            )
        cfg = cfg.replace(flags__temporal_mode=args.temporal_mode)
        if model is not None:  # same parameters in both modes: rebuild with the new config, same weights
            from model.network import ResWorld

            rebuilt = ResWorld(cfg)
            rebuilt.load_state_dict(model.state_dict())
            model = rebuilt

    opset = args.opset if args.opset is not None else DEFAULT_OPSET
    try:
        check_arguments(opset, args.deform_op, args.exporter)
    except ValueError as exc:
        return _fail(2, str(exc))
    try:
        manifest = export_model(
            cfg,
            args.out,
            model=model,
            seed=args.seed,
            opset=opset,
            deform_op=args.deform_op,
            weights_source=source,
            trained=trained,
            weights_file_sha256=file_sha,
            with_bev_future=args.with_bev_future,
            exporter=args.exporter,
        )
    except ExportError as exc:
        return _fail(1, f"{type(exc).__name__}: {exc} (no manifest written to {args.out})")
    sizes = ", ".join(f"{g.file} {(Path(args.out) / g.file).stat().st_size / 2**20:.1f} MiB" for g in manifest.graphs.values())
    print(f"exported {manifest.model_name} to {args.out} in {time.perf_counter() - start:.1f} s: {sizes}")
    return 0
