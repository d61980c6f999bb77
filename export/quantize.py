"""int8 after export: static QDQ quantisation of an export's convolutions.

    resworld quantize --model-dir artifacts/tiny --out artifacts/tiny-int8
    resworld quantize --model-dir artifacts/official --out artifacts/official-int8 --calibration-data data/synth-256x704

Default recipe (``Recipe()``): onnxruntime ``quantize_static``, QDQ format, per-channel int8
weights, uint8 activations, MinMax ranges, **convolutions only**, by default in the
image and bev stages. The bev stage's MatMuls project BEV points into the cameras
(metres and pixels) and the head's attention is small and sensitive, so both stay
fp32 (docs/export.md has the measured cost of quantising them too).

Calibration inputs are each graph's real inputs while the fp32 export plans
samples of a ``resworld synth`` dataset (its ``train`` split); the ``val`` split is
held out to measure what int8 costs: the max waypoint difference against the fp32
export, recorded in the new manifest's ``parity``. Without ``--calibration-data`` a
small dataset is rendered at the model's input size first. A model trained on real
camera data should be calibrated on frames like the ones it will serve.

The output is a complete model directory: the manifest is the source's with the
quantised graphs' hashes, ``precision`` per graph and a ``quantization`` record.
Exit status: 0 on success; 1 when quantising fails; 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from resworld_runtime.manifest import GRAPH_NAMES, Manifest, sha256_file
from resworld_runtime.offline import INPUT_KEYS, RunGraph, plan_offline

QUANT_OPS = ("Conv",)
QUANT_FORMATS = ("qdq", "qoperator")
CALIBRATION_METHODS = ("minmax", "entropy", "percentile")
Log = Callable[[str], None]


@dataclass(frozen=True)
class Recipe:
    """How one graph is quantised (``quantize_graph``'s choices, recorded in the manifest).

    Args:
        quant_format: ``qdq`` (QuantizeLinear/DequantizeLinear pairs that onnxruntime
            fuses into int8 kernels) or ``qoperator`` (QLinearConv nodes written out).
        calibrate_method: how activation ranges come from the calibration inputs.
        op_types: the op types that become int8.
        exclude_nodes: node names kept fp32 (e.g. a sensitive first or last convolution).
    """

    quant_format: str = "qdq"
    calibrate_method: str = "minmax"
    op_types: tuple[str, ...] = QUANT_OPS
    exclude_nodes: tuple[str, ...] = ()

    def check(self) -> None:
        if self.quant_format not in QUANT_FORMATS:
            raise ValueError(f"quant_format must be one of {list(QUANT_FORMATS)}, got {self.quant_format!r}")
        if self.calibrate_method not in CALIBRATION_METHODS:
            raise ValueError(f"calibrate_method must be one of {list(CALIBRATION_METHODS)}, got {self.calibrate_method!r}")
        if not self.op_types:
            raise ValueError("op_types: at least one op type to quantise")

    def describe(self) -> str:
        fmt = "QDQ" if self.quant_format == "qdq" else "QOperator (QLinearConv)"
        calib = {"minmax": "MinMax", "entropy": "entropy", "percentile": "percentile (99.999)"}[self.calibrate_method]
        text = f"static {fmt}, per-channel int8 weights, uint8 activations, {calib} ranges, ops {'/'.join(self.op_types)}"
        return text + (f", {len(self.exclude_nodes)} nodes kept fp32" if self.exclude_nodes else "")

    def to_dict(self) -> dict[str, Any]:
        return {"quant_format": self.quant_format, "calibrate_method": self.calibrate_method,
                "op_types": list(self.op_types), "exclude_nodes": list(self.exclude_nodes)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Recipe":
        return cls(d.get("quant_format", "qdq"), d.get("calibrate_method", "minmax"), tuple(d.get("op_types", QUANT_OPS)),
                   tuple(d.get("exclude_nodes", ())))


@dataclass(frozen=True)
class QuantizeOptions:
    """What ``quantize_model`` quantises and with how much data.

    Args:
        graphs: the graphs whose convolutions become int8 (the rest are copied).
        calibration_samples: k + 1 frame samples of the ``train`` split planned to record ranges.
        held_out_samples: samples of the ``val`` split the int8/fp32 difference is measured on.
        scenes, frames_per_scene, seed: the dataset rendered when none is given.
        threads: onnxruntime intra-op threads while recording and comparing.
    """

    graphs: tuple[str, ...] = ("image_stage", "bev_stage")
    calibration_samples: int = 8
    held_out_samples: int = 4
    scenes: int = 4
    frames_per_scene: int = 12
    seed: int = 11
    threads: int = 0
    recipe: Recipe = Recipe()

    def check(self) -> None:
        self.recipe.check()
        unknown = [g for g in self.graphs if g not in GRAPH_NAMES]
        if unknown or not self.graphs:
            raise ValueError(f"graphs must be a non-empty subset of {list(GRAPH_NAMES)}, got {list(self.graphs)}")
        if self.calibration_samples < 1 or self.held_out_samples < 1:
            raise ValueError("calibration_samples and held_out_samples must be >= 1")


class QuantizeError(RuntimeError):
    """Quantisation failed or produced a graph that does not load."""


# --------------------------------------------------------------------------- calibration data


def batch_of(sample: dict[str, Any]) -> dict[str, np.ndarray]:
    """One dataset sample as a batch of one, keyed like ``plan_offline``'s arguments."""
    return {k: np.asarray(sample[k])[None] for k in INPUT_KEYS}


def record_feeds(run: RunGraph, config: dict[str, Any], samples: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, np.ndarray]]]:
    """Every graph's real inputs while ``run`` plans ``samples``, split into batch-1 feeds."""
    recorded: dict[str, list[dict[str, np.ndarray]]] = {g: [] for g in GRAPH_NAMES}

    def recording(graph: str, **feeds: np.ndarray) -> dict[str, np.ndarray]:
        batch = int(next(iter(feeds.values())).shape[0])
        for i in range(batch):  # batch 1 keeps the calibrator's intermediate outputs small
            recorded[graph].append({k: np.ascontiguousarray(v[i : i + 1]) for k, v in feeds.items()})
        return run(graph, **feeds)

    for sample in samples:
        plan_offline(recording, config, **batch_of(sample))
    return recorded


def render_dataset(root: Path, height: int, width: int, scenes: int, frames: int, seed: int, log: Log) -> Path:
    """A synthetic dataset of ``height`` x ``width`` images (half train, half val) at ``root``; kept if there."""
    from resworld_data.world import RenderConfig, write_dataset

    if (root / "index.json").is_file():
        return root
    log(f"rendering {scenes} synthetic scenes x {frames} frames at {height}x{width} for calibration")
    tmp = root.with_name(root.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    write_dataset(tmp, scenes, seed, frames_per_scene=frames, render=RenderConfig(height=height, width=width),
                  val_fraction=0.5, write_depth=False)
    tmp.rename(root)
    return root


def split_samples(root: Path, manifest: Manifest, options: QuantizeOptions) -> tuple[list[dict], list[dict]]:
    """Evenly spread calibration samples of ``train`` and the first held-out samples of ``val``."""
    from resworld_data.world import SynthDataset
    from resworld_data.samples import SampleTable

    dataset = SynthDataset(root)
    size = (int(dataset.index["height"]), int(dataset.index["width"]))
    if size != (manifest.image_height, manifest.image_width):
        raise ValueError(f"{root}: images are {size[1]}x{size[0]}, the model takes {manifest.image_width}x{manifest.image_height}")
    if list(dataset.index["camera_names"]) != list(manifest.cameras):
        raise ValueError(f"{root}: cameras {dataset.index['camera_names']} differ from the model's {manifest.cameras}")
    k = int(manifest.num_frames) - 1
    calib = SampleTable(dataset, "train", k)
    held_out = SampleTable(dataset, "val", k)
    if len(calib) == 0 or len(held_out) == 0:
        raise ValueError(f"{root}: needs k + 1 = {k + 1} consecutive frames in both its train and val splits")
    picks = np.linspace(0, len(calib) - 1, min(options.calibration_samples, len(calib))).astype(int)
    return [calib[int(i)] for i in picks], [held_out[i] for i in range(min(options.held_out_samples, len(held_out)))]


# --------------------------------------------------------------------------- quantisation


class _DropMessages(logging.Filter):
    def __init__(self, text: str):
        super().__init__()
        self.text = text

    def filter(self, record: logging.LogRecord) -> bool:
        return self.text not in record.getMessage()


def quantize_graph(src: Path, dst: Path, feeds: list[dict[str, np.ndarray]], recipe: Recipe | None = None) -> None:
    """Static quantisation of one graph by ``recipe`` (the exporter already folded BatchNorm into the
    convs, so ``quant_pre_process`` would add nothing here but peak memory: docs/export.md)."""
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    recipe = recipe or Recipe()
    recipe.check()

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(feeds)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self._it, None)

    root = logging.getLogger()
    quiet = _DropMessages("pre-processing before quantization")  # the quantiser's advice, answered above
    root.addFilter(quiet)
    try:
        method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
                  "percentile": CalibrationMethod.Percentile}[recipe.calibrate_method]
        quantize_static(
            str(src), str(dst), Reader(),
            quant_format=QuantFormat.QDQ if recipe.quant_format == "qdq" else QuantFormat.QOperator,
            op_types_to_quantize=list(recipe.op_types), per_channel=True, nodes_to_exclude=list(recipe.exclude_nodes),
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, calibrate_method=method,
        )
    finally:
        root.removeFilter(quiet)


def quantize_in_subprocess(src: Path, dst: Path, feeds: list[dict[str, np.ndarray]], recipe: Recipe | None = None) -> None:
    """:func:`quantize_graph` in a child process: calibrating official peaks at several GB, and
    all of it goes back to the system when the child exits."""
    recipe = recipe or Recipe()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "feeds.npz"
        np.savez(path, **{f"{i}:{name}": value for i, f in enumerate(feeds) for name, value in f.items()})
        done = subprocess.run([sys.executable, "-m", "export.quantize", "_graph", str(src), str(dst), str(path),
                               json.dumps(recipe.to_dict())], capture_output=True, text=True)
        if done.returncode != 0:
            raise QuantizeError(f"quantising {src.name} failed (exit {done.returncode}): {done.stderr.strip()[-2000:]}")


def _load_feeds(path: Path) -> list[dict[str, np.ndarray]]:
    feeds: dict[int, dict[str, np.ndarray]] = {}
    with np.load(path) as z:
        for key in z.files:
            i, name = key.split(":", 1)
            feeds.setdefault(int(i), {})[name] = z[key]
    return [feeds[i] for i in sorted(feeds)]


def _waypoints(run: RunGraph, config: dict[str, Any], samples: Sequence[dict[str, Any]]) -> np.ndarray:
    """Cumulative final waypoints of every command mode, (S, modes, steps, 2) float64."""
    outs = [plan_offline(run, config, **batch_of(s))["final_trajectory"][0] for s in samples]
    return np.cumsum(np.asarray(outs, dtype=np.float64), axis=-2)


def quantize_model(
    model_dir: str | Path,
    out_dir: str | Path,
    options: QuantizeOptions | None = None,
    calibration_data: str | Path | None = None,
    log: Log = print,
) -> Manifest:
    """Write an int8 copy of the export in ``model_dir`` to ``out_dir``; returns its manifest."""
    from resworld_runtime.loader import RuntimeOptions, load_model

    options = options or QuantizeOptions()
    options.check()
    model_dir, out_dir = Path(model_dir), Path(out_dir)
    if out_dir.resolve() == model_dir.resolve():
        raise ValueError("--out must differ from --model-dir (the fp32 export is the reference)")
    source = Manifest.load(model_dir)
    if "int8" in source.precision.values():
        raise ValueError(f"{model_dir} is already quantised ({source.precision}); quantise its fp32 source")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        if calibration_data is None:
            root = render_dataset(Path(tmp) / "calibration", source.image_height, source.image_width,
                                  options.scenes, options.frames_per_scene, options.seed, log)
            data_source = f"synthetic world, {options.scenes} scenes x {options.frames_per_scene} frames, seed {options.seed}"
        else:
            root = Path(calibration_data)
            if not (root / "index.json").is_file():
                raise ValueError(f"--calibration-data {root}: not a dataset directory (no index.json; see `resworld synth`)")
            data_source = f"dataset {root.name}"
        calib, held_out = split_samples(root, source, options)

        fp32 = load_model(model_dir, RuntimeOptions(intra_op_threads=options.threads))
        log(f"recording calibration inputs from {len(calib)} samples")
        recorded = record_feeds(fp32.run, source.config, calib)
        reference = _waypoints(fp32.run, source.config, held_out)
        del fp32

        staging = out_dir.with_name(out_dir.name + ".partial")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        manifest = Manifest.from_dict(source.to_dict())
        for graph in GRAPH_NAMES:
            src = model_dir / source.graphs[graph].file
            dst = staging / source.graphs[graph].file
            if graph in options.graphs:
                log(f"quantising {graph} on {len(recorded[graph])} calibration inputs")
                quantize_in_subprocess(src, dst, recorded[graph], options.recipe)
            else:
                shutil.copyfile(src, dst)
            manifest.graphs[graph].sha256 = sha256_file(dst)
        manifest.precision = {g: ("int8" if g in options.graphs else "fp32") for g in GRAPH_NAMES}
        manifest.model_version = f"{source.model_version}+int8"
        manifest.quantization = {
            "recipe": options.recipe.describe(),
            **options.recipe.to_dict(),
            "graphs": list(options.graphs),
            "calibration": f"{data_source}: {len(calib)} samples of the train split",
            "source_model_hash": source.model_hash,
        }
        manifest.save(staging)

        int8 = load_model(staging, RuntimeOptions(intra_op_threads=options.threads))
        quantised = _waypoints(int8.run, manifest.config, held_out)
        del int8
        manifest.parity = dict(manifest.parity)
        manifest.parity["int8_vs_fp32"] = {
            "max_waypoint_diff_m": float(np.abs(quantised - reference).max()),
            "mean_waypoint_diff_m": float(np.abs(quantised - reference).mean()),
            "held_out_samples": len(held_out),
            "held_out": f"{data_source}: val split",
        }
        manifest.save(staging)
    shutil.rmtree(out_dir, ignore_errors=True)
    staging.rename(out_dir)
    log(f"wrote {out_dir} in {time.perf_counter() - start:.0f} s; held-out max waypoint difference vs fp32 "
        f"{manifest.parity['int8_vs_fp32']['max_waypoint_diff_m']:.4f} m on {len(held_out)} samples")
    return manifest


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = QuantizeOptions()
    parser.add_argument("--model-dir", type=Path, required=True, help="the fp32 export (manifest.json + three graphs)")
    parser.add_argument("--out", type=Path, required=True, help="the int8 model directory to write")
    parser.add_argument("--calibration-data", type=Path, default=None,
                        help="a `resworld synth`-format dataset at the model's input size (default: render one)")
    parser.add_argument("--graphs", default=",".join(defaults.graphs),
                        help=f"graphs whose convolutions become int8 (default {','.join(defaults.graphs)})")
    parser.add_argument("--calibration-samples", type=int, default=defaults.calibration_samples)
    parser.add_argument("--held-out-samples", type=int, default=defaults.held_out_samples)
    parser.add_argument("--threads", type=int, default=defaults.threads, help="onnxruntime threads (0 = its default)")
    parser.add_argument("--format", dest="quant_format", choices=QUANT_FORMATS, default=defaults.recipe.quant_format,
                        help="qdq (default) or qoperator (QLinearConv nodes)")
    parser.add_argument("--calibrate-method", choices=CALIBRATION_METHODS, default=defaults.recipe.calibrate_method,
                        help="activation ranges from the calibration inputs (default %(default)s)")
    parser.add_argument("--exclude-nodes", default="", help="comma-separated node names kept fp32")


def run(args: argparse.Namespace) -> int:
    from resworld_runtime.manifest import ManifestError

    try:
        options = QuantizeOptions(
            graphs=tuple(g.strip() for g in args.graphs.split(",") if g.strip()),
            calibration_samples=args.calibration_samples,
            held_out_samples=args.held_out_samples,
            threads=args.threads,
            recipe=Recipe(quant_format=args.quant_format, calibrate_method=args.calibrate_method,
                          exclude_nodes=tuple(n.strip() for n in args.exclude_nodes.split(",") if n.strip())),
        )
        options.check()
    except ValueError as exc:
        print(f"resworld quantize: error: {exc}", file=sys.stderr)
        return 2
    try:
        quantize_model(args.model_dir, args.out, options, args.calibration_data)
    except (ValueError, ManifestError) as exc:
        print(f"resworld quantize: error: {exc}", file=sys.stderr)
        return 2
    except QuantizeError as exc:
        print(f"resworld quantize: error: {exc}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str]) -> int:
    """``python -m export.quantize _graph SRC DST FEEDS.npz RECIPE_JSON`` (the child of :func:`quantize_in_subprocess`)."""
    if len(argv) != 5 or argv[0] != "_graph":
        print("usage: python -m export.quantize _graph SRC DST FEEDS.npz RECIPE_JSON (use `resworld quantize`)", file=sys.stderr)
        return 2
    quantize_graph(Path(argv[1]), Path(argv[2]), _load_feeds(Path(argv[3])), Recipe.from_dict(json.loads(argv[4])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
