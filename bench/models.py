"""The models a run measures: exports cached on disk, the PyTorch twin in memory.

Each benchmark model is one config in one temporal mode (``tiny`` in ``warp`` and
``project``, ``official`` in its released ``project`` mode), exported once with
``export.exporter.export_model`` into ``<cache>/<name>`` and reused while the
directory's manifest matches: same config, same weights (sha256 over the state
dict), same exporter settings and torch/onnx versions, and every graph's hash.
Weights: a checkpoint when given (the shipped ``weights/tiny.safetensors``), else
a seeded random init, as ``make export`` does.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from resworld_runtime.manifest import Manifest, ManifestError, sha256_file

Log = Callable[[str], None]


@dataclass
class BenchModel:
    """One exported model and the PyTorch network it came from (same weights)."""

    name: str  # e.g. "tiny-warp"
    cfg: Any  # model.config.ResWorldConfig
    model_dir: Path
    manifest: Manifest
    torch_model: Any  # model.network.ResWorld, eval mode
    weights_source: str
    reused_export: bool
    export_s: float

    @property
    def mode(self) -> str:
        return self.cfg.flags.temporal_mode

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "config": self.cfg.name,
            "temporal_mode": self.mode,
            "model_dir": str(self.model_dir),
            "model_hash": self.manifest.model_hash,
            "weights_source": self.weights_source,
            "reused_export": self.reused_export,
            "export_s": round(self.export_s, 1),
            "parameters": int(sum(p.numel() for p in self.torch_model.parameters())),
        }


def _export_matches(model_dir: Path, cfg: Any, state_dict_sha256: str) -> Manifest | None:
    """The manifest in ``model_dir`` if it describes exactly this config and these weights."""
    import onnx
    import torch

    from export.rewrites import REWRITES

    try:
        manifest = Manifest.load(model_dir, verify=True)
    except (ManifestError, OSError):
        return None
    same = (
        manifest.config == json.loads(cfg.to_json())
        and manifest.state_dict_sha256 == state_dict_sha256
        and manifest.deform_op == "gridsample"
        and manifest.versions.get("torch") == torch.__version__
        and manifest.versions.get("onnx") == onnx.__version__
        # exported with every rewrite the exporter has now (an older export would time older graphs)
        and all(set(manifest.rewrites.get(g, {})) == set(REWRITES) for g in manifest.graphs)
    )
    return manifest if same else None


def prepare_model(
    cfg: Any,
    cache_dir: Path,
    name: str,
    seed: int = 0,
    checkpoint: Path | None = None,
    log: Log = print,
) -> BenchModel:
    """Build (or load) the PyTorch model, then reuse or make its export under ``cache_dir / name``."""
    import torch

    from export.exporter import export_model
    from model.checkpoint import load_checkpoint, state_dict_sha256
    from model.network import ResWorld

    if checkpoint is not None:
        ckpt_cfg, model = load_checkpoint(checkpoint)
        if ckpt_cfg.flags.temporal_mode != cfg.flags.temporal_mode:
            raise ValueError(f"{checkpoint} was trained in {ckpt_cfg.flags.temporal_mode} mode, {name} needs {cfg.flags.temporal_mode}")
        cfg, source = ckpt_cfg, f"checkpoint {checkpoint}"
    else:
        torch.manual_seed(seed)
        model = ResWorld(cfg)
        source = f"random-init seed {seed}"
    model.eval()
    model_dir = Path(cache_dir) / name
    manifest = _export_matches(model_dir, cfg, state_dict_sha256(model.state_dict()))
    if manifest is not None:
        log(f"{name}: reusing the export in {model_dir} (hash {manifest.model_hash})")
        return BenchModel(name, cfg, model_dir, manifest, model, source, True, 0.0)
    log(f"{name}: exporting to {model_dir} (config {cfg.name}, {cfg.flags.temporal_mode} mode, {source}) ...")
    start = time.perf_counter()
    # parity with PyTorch is the exporter's own test; the stages section reports the difference it sees
    manifest = export_model(
        cfg, model_dir, model=model, seed=seed, weights_source=source, trained=checkpoint is not None,
        weights_file_sha256=sha256_file(checkpoint) if checkpoint is not None else None, validate=False, log=None,
    )
    took = time.perf_counter() - start
    log(f"{name}: exported in {took:.0f} s")
    return BenchModel(name, cfg, model_dir, manifest, model, source, False, took)


# --------------------------------------------------------------------------- graph runners

RunGraph = Callable[..., dict[str, np.ndarray]]  # run(graph_name, **feeds) -> outputs by name


def ort_runtime(
    model_dir: Path,
    threads: int,
    graph_optimization: str = "all",
    extra: dict[str, str] | None = None,
    files: dict[str, Path] | None = None,
):
    """``resworld_runtime.loader.ModelRuntime`` of an export, as the service builds it.

    ``files`` (graph name -> ONNX file) loads only those graphs, from those files
    (quantised or converted variants with the manifest's inputs and outputs);
    None loads the export's own three graphs.
    """
    import onnxruntime as ort

    from resworld_runtime.manifest import Manifest
    from resworld_runtime.loader import ModelRuntime, RuntimeOptions, load_model, session_options

    options = RuntimeOptions(
        intra_op_threads=threads, inter_op_threads=1, graph_optimization=graph_optimization,
        extra_session_config=dict(extra or {}),
    )
    if files is None:
        return load_model(model_dir, options)
    manifest = Manifest.load(model_dir, verify=False)
    sessions = {
        graph: ort.InferenceSession(str(path), sess_options=session_options(options, manifest), providers=options.provider_list())
        for graph, path in files.items()
    }
    return ModelRuntime(Path(model_dir), manifest, sessions, options)


def torch_runner(bench_model: BenchModel, autocast_dtype: Any = None, compile_mode: str | None = None) -> RunGraph:
    """The stage modules of ``bench_model`` behind the ``run(graph, **feeds)`` interface.

    The modules are the exporter's own wrappers (``export.exporter.stage_module``), so
    PyTorch computes exactly what each graph computes. ``autocast_dtype``
    (``torch.bfloat16``) runs them under CPU autocast. ``compile_mode`` wraps each
    module in ``torch.compile`` (inductor, that mode: "default", "max-autotune", ...);
    the first call of each graph compiles it.
    """
    import contextlib

    import torch

    from export import specs
    from export.exporter import stage_module

    graph_specs = specs.graph_specs(bench_model.cfg)
    modules = {name: stage_module(bench_model.torch_model, spec) for name, spec in graph_specs.items()}
    if compile_mode is not None:
        modules = {name: torch.compile(m, backend="inductor", mode=compile_mode, dynamic=False) for name, m in modules.items()}

    def run(graph: str, **feeds: np.ndarray) -> dict[str, np.ndarray]:
        spec = graph_specs[graph]
        args = [torch.from_numpy(np.ascontiguousarray(feeds[name])) for name in spec.input_names if name in feeds]
        amp = torch.autocast("cpu", dtype=autocast_dtype) if autocast_dtype is not None else contextlib.nullcontext()
        with torch.inference_mode(), amp:
            out = modules[graph](*args)
        out = out if isinstance(out, tuple) else (out,)
        return {name: t.float().numpy() for name, t in zip(spec.output_names, out)}

    return run
