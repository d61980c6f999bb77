"""Load an exported model directory into onnxruntime sessions, torch-free.

Used by the service, the evaluator, the benchmarks and the tests::

    model = load_model("artifacts/tiny", RuntimeOptions(intra_op_threads=2))
    frustum = model.run("image_stage", images=..., intrinsics=..., ...)["frustum"]

Loading checks the manifest's hashes, creates one session per graph with the
requested providers and threads, and registers the custom op library when the
manifest names one (a graph with a custom node cannot load any other way).

Execution providers: ``RuntimeOptions.providers`` lists them in priority order
(``CPUExecutionProvider`` last is the fallback for nodes the others cannot run)
and ``provider_options`` carries each one's settings (CUDA ``device_id``,
TensorRT ``trt_fp16_enable``, ...). With ``io_binding`` every graph runs through
onnxruntime's IO binding: inputs become ``OrtValue`` s on the first provider's
device, outputs are allocated there, and :meth:`ModelRuntime.run_values` returns
them without copying to the host, so a caller can keep state on the device.
The GPU providers come with the ``onnxruntime-gpu`` wheel (the ``serve-gpu``
extra); on the CPU provider IO binding is exercised by the tests.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from resworld_runtime.manifest import GRAPH_NAMES, Manifest, ManifestError

ARENA_EXTEND_STRATEGIES = {"next_power_of_two": "kNextPowerOfTwo", "same_as_requested": "kSameAsRequested"}
# provider -> the OrtValue device type its outputs live on (IO binding)
PROVIDER_DEVICES = {"CPUExecutionProvider": "cpu", "CUDAExecutionProvider": "cuda", "TensorrtExecutionProvider": "cuda"}
KNOWN_PROVIDERS = tuple(PROVIDER_DEVICES)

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
            graph (the measured cost: docs/BENCHMARKS.md section 5b).
        extra_session_config: further onnxruntime session config entries (they win
            over the fields above).
        provider_options: per provider its onnxruntime options (string values), e.g.
            ``{"CUDAExecutionProvider": {"device_id": "0"}}``; a provider not listed in
            ``providers`` may not have options.
        enable_cpu_mem_arena: onnxruntime's CPU arena. On, a session keeps the peak of
            its largest call (warm-up with a batch of 8 official frames leaves GBs
            held); off, memory goes back after each call at some cost per call on
            small models (docs/BENCHMARKS.md section 7).
        arena_extend_strategy: how the CPU arena grows: ``next_power_of_two``
            (onnxruntime's default; up to 2x over-allocation) or ``same_as_requested``.
        io_binding: run graphs through IO binding (``OrtValue`` inputs and outputs on
            the first provider's device).
    """

    intra_op_threads: int = 0
    inter_op_threads: int = 1
    graph_optimization: str = "all"
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    verify_hashes: bool = True
    allow_spinning: bool = False
    extra_session_config: dict[str, str] = field(default_factory=dict)
    provider_options: dict[str, dict[str, str]] = field(default_factory=dict)
    enable_cpu_mem_arena: bool = True
    arena_extend_strategy: str = "next_power_of_two"
    io_binding: bool = False

    def check(self) -> None:
        """Refuse options onnxruntime would reject later, or silently ignore, naming the field."""
        if not self.providers:
            raise ValueError("providers: at least one execution provider is needed")
        unknown = [p for p in self.providers if p not in KNOWN_PROVIDERS]
        if unknown:
            raise ValueError(f"providers: unknown {unknown}; choose from {list(KNOWN_PROVIDERS)}")
        stray = [p for p in self.provider_options if p not in self.providers]
        if stray:
            raise ValueError(f"provider_options: {stray} not in providers {list(self.providers)}")
        if self.arena_extend_strategy not in ARENA_EXTEND_STRATEGIES:
            raise ValueError(f"arena_extend_strategy must be one of {sorted(ARENA_EXTEND_STRATEGIES)}")
        if self.graph_optimization not in GRAPH_OPT_LEVELS:
            raise ValueError(f"graph_optimization must be one of {sorted(GRAPH_OPT_LEVELS)}")

    def provider_list(self) -> list[tuple[str, dict[str, str]]]:
        """``providers`` with their options, as ``InferenceSession(providers=...)`` takes them."""
        return [(p, dict(self.provider_options.get(p, {}))) for p in self.providers]

    @property
    def device(self) -> str:
        """The OrtValue device type of the first provider (where IO-bound outputs live)."""
        return PROVIDER_DEVICES[self.providers[0]]

    @property
    def device_id(self) -> int:
        return int(self.provider_options.get(self.providers[0], {}).get("device_id", 0))


def session_options(options: RuntimeOptions, manifest: Manifest | None = None) -> ort.SessionOptions:
    so = ort.SessionOptions()
    options.check()
    so.enable_cpu_mem_arena = options.enable_cpu_mem_arena
    so.graph_optimization_level = GRAPH_OPT_LEVELS[options.graph_optimization]
    so.intra_op_num_threads = options.intra_op_threads
    so.inter_op_num_threads = options.inter_op_threads
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    spin = "1" if options.allow_spinning else "0"
    entries = {"session.intra_op.allow_spinning": spin, "session.inter_op.allow_spinning": spin}
    if options.enable_cpu_mem_arena and options.arena_extend_strategy != "next_power_of_two":
        # the CPU provider takes no arena settings of its own: a shared (environment) arena
        # allocator carries the growth policy, and the session is told to use it
        _register_cpu_arena(options.arena_extend_strategy)
        entries["session.use_env_allocators"] = "1"
    entries.update(options.extra_session_config)
    for key, value in entries.items():
        so.add_session_config_entry(key, value)
    if manifest is not None and manifest.custom_ops:
        register_custom_ops(so, manifest.custom_ops)
    return so


@functools.lru_cache(maxsize=None)
def _register_cpu_arena(strategy: str) -> None:
    """Register onnxruntime's process-wide CPU arena allocator with ``strategy`` (once per process:
    the environment is onnxruntime's own singleton, shared by every session that opts in)."""
    config = ort.OrtArenaCfg({"arena_extend_strategy": 1 if ARENA_EXTEND_STRATEGIES[strategy] == "kSameAsRequested" else 0})
    memory = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
    ort.create_and_register_allocator(memory, config)


def register_custom_ops(so: ort.SessionOptions, custom_ops: dict[str, Any]) -> None:
    """Register the kernels a manifest's ``custom_ops`` entry names."""
    from resworld_runtime import custom_ops as kernels  # torch-free; imported only when needed

    kernels.register(so, custom_ops)


class ModelRuntime:
    """The three graphs of one exported model, ready to run.

    ``options`` decides how :meth:`run` feeds them: plain ``session.run`` (host numpy
    in and out), or IO binding when ``options.io_binding`` is set.
    """

    def __init__(
        self,
        model_dir: Path,
        manifest: Manifest,
        sessions: dict[str, ort.InferenceSession],
        options: RuntimeOptions | None = None,
    ):
        self.model_dir = model_dir
        self.manifest = manifest
        self.sessions = sessions
        self.options = options or RuntimeOptions()
        self._output_names = {name: [o.name for o in s.get_outputs()] for name, s in sessions.items()}
        self._input_names = {name: [i.name for i in s.get_inputs()] for name, s in sessions.items()}

    def input_names(self, graph: str) -> list[str]:
        return list(self._input_names[graph])

    def _checked(self, graph: str, feeds: dict[str, Any]) -> dict[str, Any]:
        expected = self._input_names[graph]
        missing = [n for n in expected if n not in feeds]
        if missing:
            raise ValueError(f"{graph}: missing inputs {missing}")
        return {n: feeds[n] for n in expected}

    def run(self, graph: str, **feeds: np.ndarray) -> dict[str, np.ndarray]:
        """Run one graph; feeds by input name, returns outputs by name (host numpy arrays)."""
        if self.options.io_binding:
            return {k: v.numpy() for k, v in self.run_values(graph, **feeds).items()}
        outputs = self.sessions[graph].run(self._output_names[graph], self._checked(graph, feeds))
        return dict(zip(self._output_names[graph], outputs))

    def to_device(self, array: np.ndarray) -> ort.OrtValue:
        """``array`` as an OrtValue on the first provider's device (one host-to-device copy)."""
        return ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(array), self.options.device, self.options.device_id)

    def run_values(self, graph: str, **feeds: np.ndarray | ort.OrtValue) -> dict[str, ort.OrtValue]:
        """Run one graph through IO binding; outputs stay on the device as OrtValues.

        A feed that already is an OrtValue (a cached stage output) is bound where it
        lives and not copied; numpy feeds are copied to the device once.
        """
        binding = self.sessions[graph].io_binding()
        for name, value in self._checked(graph, feeds).items():
            binding.bind_ortvalue_input(name, value if isinstance(value, ort.OrtValue) else self.to_device(value))
        for name in self._output_names[graph]:
            binding.bind_output(name, self.options.device, self.options.device_id)
        self.sessions[graph].run_with_iobinding(binding)
        return dict(zip(self._output_names[graph], binding.get_outputs()))


def load_model(model_dir: str | os.PathLike[str], options: RuntimeOptions | None = None) -> ModelRuntime:
    """Read the manifest, verify hashes, and build one session per graph."""
    options = options or RuntimeOptions()
    options.check()
    model_dir = Path(model_dir)
    manifest = Manifest.load(model_dir, verify=options.verify_hashes)
    sessions: dict[str, ort.InferenceSession] = {}
    for name in GRAPH_NAMES:
        path = model_dir / manifest.graphs[name].file
        so = session_options(options, manifest)
        try:
            sessions[name] = ort.InferenceSession(str(path), sess_options=so, providers=options.provider_list())
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ManifestError(f"graph {name!r} ({path.name}) could not be loaded: {exc}") from exc
    return ModelRuntime(model_dir, manifest, sessions, options)
