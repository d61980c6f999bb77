"""Load an exported model directory into onnxruntime sessions, torch-free.

Used by the service, the evaluator, the benchmarks and the tests::

    model = load_model("artifacts/tiny", RuntimeOptions(intra_op_threads=2))
    frustum = model.run("image_stage", images=..., intrinsics=..., ...)["frustum"]

Loading checks the manifest's hashes, creates one session per graph with the
requested providers and threads, and registers the custom op library when the
manifest names one (a graph with a custom node cannot load any other way).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from export.manifest import GRAPH_NAMES, Manifest, ManifestError

GRAPH_OPT_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


@dataclass(frozen=True)
class RuntimeOptions:
    """How the onnxruntime sessions are built.

    Args:
        intra_op_threads: threads inside one op (0 = onnxruntime's default).
        inter_op_threads: threads across independent ops.
        graph_optimization: one of ``GRAPH_OPT_LEVELS``.
        providers: execution providers in priority order.
        verify_hashes: refuse files whose sha256 differs from the manifest.
        allow_spinning: let idle intra-op threads spin-wait for work. Off by default:
            the three graphs run one after another, each with its own thread pool, and
            a pool that spins after its graph finished steals the cores from the next
            graph (a frame took 2.4x as long with spinning on a quiet 2-core machine;
            docs/BENCHMARKS.md section 5b).
        extra_session_config: further onnxruntime session config entries (they win
            over the fields above).
    """

    intra_op_threads: int = 0
    inter_op_threads: int = 1
    graph_optimization: str = "all"
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    verify_hashes: bool = True
    allow_spinning: bool = False
    extra_session_config: dict[str, str] = field(default_factory=dict)


def session_options(options: RuntimeOptions, manifest: Manifest | None = None) -> ort.SessionOptions:
    so = ort.SessionOptions()
    if options.graph_optimization not in GRAPH_OPT_LEVELS:
        raise ValueError(f"graph_optimization must be one of {sorted(GRAPH_OPT_LEVELS)}")
    so.graph_optimization_level = GRAPH_OPT_LEVELS[options.graph_optimization]
    so.intra_op_num_threads = options.intra_op_threads
    so.inter_op_num_threads = options.inter_op_threads
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    spin = "1" if options.allow_spinning else "0"
    entries = {"session.intra_op.allow_spinning": spin, "session.inter_op.allow_spinning": spin}
    entries.update(options.extra_session_config)
    for key, value in entries.items():
        so.add_session_config_entry(key, value)
    if manifest is not None and manifest.custom_ops:
        register_custom_ops(so, manifest.custom_ops)
    return so


def register_custom_ops(so: ort.SessionOptions, custom_ops: dict[str, Any]) -> None:
    """Register the kernels a manifest's ``custom_ops`` entry names."""
    from export import custom_ops as kernels  # torch-free; imported only when needed

    kernels.register(so, custom_ops)


class ModelRuntime:
    """The three graphs of one exported model, ready to run."""

    def __init__(self, model_dir: Path, manifest: Manifest, sessions: dict[str, ort.InferenceSession]):
        self.model_dir = model_dir
        self.manifest = manifest
        self.sessions = sessions
        self._output_names = {name: [o.name for o in s.get_outputs()] for name, s in sessions.items()}
        self._input_names = {name: [i.name for i in s.get_inputs()] for name, s in sessions.items()}

    def input_names(self, graph: str) -> list[str]:
        return list(self._input_names[graph])

    def run(self, graph: str, **feeds: np.ndarray) -> dict[str, np.ndarray]:
        """Run one graph; feeds by input name, returns outputs by name."""
        expected = self._input_names[graph]
        missing = [n for n in expected if n not in feeds]
        if missing:
            raise ValueError(f"{graph}: missing inputs {missing}")
        outputs = self.sessions[graph].run(self._output_names[graph], {n: feeds[n] for n in expected})
        return dict(zip(self._output_names[graph], outputs))


def load_model(model_dir: str | os.PathLike[str], options: RuntimeOptions | None = None) -> ModelRuntime:
    """Read the manifest, verify hashes, and build one session per graph."""
    options = options or RuntimeOptions()
    model_dir = Path(model_dir)
    manifest = Manifest.load(model_dir, verify=options.verify_hashes)
    sessions: dict[str, ort.InferenceSession] = {}
    for name in GRAPH_NAMES:
        path = model_dir / manifest.graphs[name].file
        so = session_options(options, manifest)
        try:
            sessions[name] = ort.InferenceSession(str(path), sess_options=so, providers=list(options.providers))
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ManifestError(f"graph {name!r} ({path.name}) could not be loaded: {exc}") from exc
    return ModelRuntime(model_dir, manifest, sessions)
