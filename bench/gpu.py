"""``make bench-gpu``: onnxruntime's CUDA and TensorRT providers against PyTorch on one NVIDIA GPU.

    make bench-gpu                                   # on a GPU machine: venv, exports, run, docs/BENCHMARKS-GPU.md
    resworld bench gpu --write-docs                  # the run alone, in a Python with CUDA torch and onnxruntime-gpu
    resworld bench gpu --dry-run --configs tiny --json /tmp/gpu.json    # everything but the GPU calls, on the CPU

Per config (``tiny``: the shipped weights, ``warp`` mode; ``official``: random init
seed 0, its released ``project`` mode) the exports are made with the project's
exporter (``bench.models.prepare_model``), then one *stateful frame* is timed: the
new frame's image stage, its bev stage (``project``: all k + 1 frames), the head,
with the history cached as the service caches it (``warp``: the k past BEVs;
``project``: the k past frustums). The variants, timed side by side in alternating
rounds (one call of each per round, warm-up excluded):

* onnxruntime ``CUDAExecutionProvider`` with IO binding: the history is kept on the
  device as ``OrtValue`` s (``resworld_runtime.device.DeviceArrays`` does the take,
  stack and reshape there, as the service's engine does); only the new frame's
  inputs cross to the GPU and only the trajectories come back;
* the same provider with plain ``session.run`` (host copies of every input and
  output): what IO binding is worth;
* ``TensorrtExecutionProvider`` (CUDA and CPU behind it for what TensorRT cannot
  run) at fp16 and fp32, IO binding, engines cached under ``--cache-dir``;
* PyTorch eager on CUDA (the exporter's own stage modules, history as CUDA tensors)
  and ``torch.compile`` (inductor) of the same modules.

Every time is host wall clock from the call to the trajectories on the host (a
device-to-host copy, so the GPU work is finished). Medians, p99 and each variant's
speed against the best PyTorch (``torch best / variant``, bootstrap 95 % interval
over the paired rounds) go to ``docs/BENCHMARKS-GPU.md`` and ``docs/benchmarks-gpu.json``
(``--write-docs``, which also writes the short section ``gpu`` of
``docs/BENCHMARKS.md``; a dry run never writes docs/).

``--dry-run`` runs all of it on the CPU: the exports, the sessions with
``CPUExecutionProvider`` put where a GPU provider is asked (IO binding on the CPU
provider), PyTorch on the CPU, ``torch.compile`` with the ``eager`` backend (graph
capture without code generation), one round, the report written. It checks the
code path, never a number. ``--configs tiny`` keeps it to about a minute (the test,
``tests/bench/test_gpu_dry_run.py``); official adds its export (46 s on the 2-core
CPU machine) and six variants of CPU frames that take seconds each.
"""

from __future__ import annotations

import argparse
import ctypes
import importlib.util
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

DOCS_MARKDOWN = Path("docs/BENCHMARKS-GPU.md")
DOCS_JSON = Path("docs/benchmarks-gpu.json")
BENCHMARKS_PAGE = Path("docs/BENCHMARKS.md")
DOCS_COMMAND = "resworld bench gpu --write-docs"  # what make bench-gpu runs (the pending page quotes it)
CONFIGS = ("tiny", "official")
TINY_CHECKPOINT = Path("weights/tiny.safetensors")
Log = Callable[[str], None]

# The estimate the page states, and how it is made up (seconds on one H100-class GPU with a 16-core host).
ESTIMATE_S: dict[str, float] = {
    "venv: CUDA torch, onnxruntime-gpu, tensorrt from the package registry (several GB of wheels; skipped once made)": 150,
    "exports on the host CPU (official took 46 s on the 2-core CPU machine under load; tiny less)": 45,
    "TensorRT engine builds (fp16 and fp32, both configs, both batches; cached for a rerun)": 150,
    "torch.compile (inductor) of the three stage modules, both configs at batch 1": 90,
    "warm-up and timed rounds (official at tens of ms per frame x 6 variants x 30 rounds x 2 batches)": 45,
}


@dataclass(frozen=True)
class Variant:
    """One way of running a stateful frame.

    Args:
        name: the row label.
        engine: ``ort`` or ``torch``.
        provider: the onnxruntime provider asked for (``ort``).
        io_binding: history on the device, IO binding (``ort``).
        trt_fp16: TensorRT builds fp16 engines.
        compile: wrap the stage modules in ``torch.compile`` (``torch``).
        batches: the batch sizes it is timed at (None: every batch of the run; compile time limits torch.compile).
    """

    name: str
    engine: str
    provider: str | None = None
    io_binding: bool = False
    trt_fp16: bool = False
    compile: bool = False
    batches: tuple[int, ...] | None = None


VARIANTS: tuple[Variant, ...] = (
    Variant("onnxruntime CUDA, IO binding", "ort", "CUDAExecutionProvider", io_binding=True),
    Variant("onnxruntime CUDA, host copies", "ort", "CUDAExecutionProvider"),
    Variant("onnxruntime TensorRT fp16, IO binding", "ort", "TensorrtExecutionProvider", io_binding=True, trt_fp16=True),
    Variant("onnxruntime TensorRT fp32, IO binding", "ort", "TensorrtExecutionProvider", io_binding=True),
    Variant("PyTorch eager (CUDA)", "torch"),
    Variant("torch.compile (CUDA, inductor)", "torch", compile=True, batches=(1,)),
)
TORCH_VARIANTS = tuple(v.name for v in VARIANTS if v.engine == "torch")
CORE_VARIANTS = ("onnxruntime CUDA, IO binding", "PyTorch eager (CUDA)")  # a run without these has failed


@dataclass(frozen=True)
class GpuBenchConfig:
    """One ``resworld bench gpu`` run.

    Args:
        configs: model configs (``tiny``, ``official``).
        batches: batch sizes (frames of as many sessions per call).
        rounds: timed rounds (one call of every variant each); the dry run uses 1.
        warmup: untimed calls of each variant first (TensorRT builds its engines, torch.compile compiles).
        dry_run: everything on the CPU (module docstring).
        cache_dir: exports and TensorRT engines.
        tiny_checkpoint: the tiny weights (None or missing: seeded random init).
        device_id: the CUDA device.
        budget_s: measurements not started by then are skipped (and said so), to keep the run's length.
    """

    configs: tuple[str, ...] = CONFIGS
    batches: tuple[int, ...] = (1, 8)
    rounds: int = 30
    warmup: int = 3
    dry_run: bool = False
    cache_dir: Path = Path("artifacts/gpu")
    tiny_checkpoint: Path | None = TINY_CHECKPOINT
    device_id: int = 0
    budget_s: float = 330.0  # 8 minutes less the venv's estimate: the run's own share (ESTIMATE_S)

    def __post_init__(self) -> None:
        problems = []
        unknown = [c for c in self.configs if c not in CONFIGS]
        if unknown or not self.configs:
            problems.append(f"configs: unknown {unknown}; choose from {', '.join(CONFIGS)}")
        if not self.batches or any(b < 1 for b in self.batches):
            problems.append(f"batches must be positive, got {list(self.batches)}")
        if self.rounds < 1 or self.warmup < 0 or self.device_id < 0:
            problems.append("rounds must be >= 1, warmup and device_id >= 0")
        if not self.budget_s > 0:
            problems.append(f"budget_s must be > 0, got {self.budget_s}")
        if problems:
            raise ValueError("; ".join(problems))

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out.update(configs=list(self.configs), batches=list(self.batches), cache_dir=str(self.cache_dir),
                   tiny_checkpoint=None if self.tiny_checkpoint is None else str(self.tiny_checkpoint))
        return out


# --------------------------------------------------------------------------- what the machine has


def gpu_check() -> dict[str, Any]:
    """What this machine and this Python have for the run; ``problems`` says what is missing."""
    out: dict[str, Any] = {"problems": []}
    smi = shutil.which("nvidia-smi")
    out["nvidia_smi"] = None
    if smi is None:
        out["problems"].append("nvidia-smi not found: no NVIDIA driver on this machine")
    else:
        try:
            query = subprocess.run([smi, "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
                                   capture_output=True, text=True, timeout=30)
            out["nvidia_smi"] = query.stdout.strip() or None
            if query.returncode != 0 or not query.stdout.strip():
                out["problems"].append(f"nvidia-smi sees no GPU: {(query.stderr or query.stdout).strip()[:200]}")
        except (OSError, subprocess.TimeoutExpired) as exc:
            out["problems"].append(f"nvidia-smi failed: {exc}")
    try:
        import torch

        out["torch"] = torch.__version__
        out["torch_cuda"] = torch.version.cuda
        out["torch_cuda_available"] = bool(torch.cuda.is_available())
        if out["torch_cuda_available"]:
            out["gpu"] = torch.cuda.get_device_name(0)
        else:
            out["problems"].append(f"torch {torch.__version__} has no usable CUDA device (torch.version.cuda = "
                                   f"{torch.version.cuda}: a CPU build needs the CUDA one: make bench-gpu-venv)")
    except ImportError:
        out["problems"].append("torch is not installed")
    try:
        import onnxruntime as ort

        out["onnxruntime"] = ort.__version__
        out["onnxruntime_providers"] = list(ort.get_available_providers())
        if "CUDAExecutionProvider" not in out["onnxruntime_providers"]:
            out["problems"].append(f"onnxruntime {ort.__version__} has no CUDAExecutionProvider (the CPU wheel: install "
                                   "onnxruntime-gpu instead of onnxruntime)")
    except ImportError:
        out["problems"].append("onnxruntime is not installed")
    spec = importlib.util.find_spec("tensorrt")
    out["tensorrt"] = None
    if spec is not None:
        try:
            import tensorrt

            out["tensorrt"] = tensorrt.__version__
        except Exception as exc:  # a broken TensorRT install is reported, the rest of the run goes on
            out["tensorrt_error"] = repr(exc)
    return out


def preload_gpu_libraries() -> list[str]:
    """Load the CUDA, cuDNN and TensorRT libraries of the pip wheels so onnxruntime's providers find them.

    onnxruntime-gpu looks the libraries up by name; in a virtual environment they sit in
    the ``nvidia-*`` and ``tensorrt_*libs`` packages, not on the loader's path. Importing
    torch loads CUDA and cuDNN; ``onnxruntime.preload_dlls`` (newer releases) does the
    same; TensorRT's are loaded here, by path, with their symbols global.
    """
    loaded = []
    try:
        import torch  # noqa: F401  (loads libcudart, libcublas, libcudnn of its wheels)
    except ImportError:
        pass
    import onnxruntime as ort

    if hasattr(ort, "preload_dlls"):
        try:
            ort.preload_dlls()
            loaded.append("onnxruntime.preload_dlls")
        except Exception:  # libraries a provider still misses show in its session error
            pass
    for package in ("tensorrt_libs", "tensorrt_cu13_libs", "tensorrt_cu12_libs"):
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            continue
        for folder in spec.submodule_search_locations:
            for lib in sorted(Path(folder).glob("libnvinfer*.so*")):
                try:
                    ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
                    loaded.append(lib.name)
                except OSError:
                    pass
    return loaded


# --------------------------------------------------------------------------- the stateful frame, any engine


class TorchArrays:
    """``DeviceArrays``' operations on torch tensors (the PyTorch variants' history stays on their device)."""

    on_device = True

    def __init__(self, device: str):
        self.device = device

    def put(self, array: Any) -> Any:
        import torch

        return array if isinstance(array, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(array)).to(self.device)

    def take(self, batch: Any, index: int) -> Any:
        return batch[index]

    def stack(self, items: list[Any], leading: tuple[int, ...]) -> Any:
        import torch

        stacked = torch.stack([self.put(x) for x in items])
        return stacked.reshape(leading + tuple(stacked.shape[1:]))

    def reshape(self, x: Any, shape: tuple[int, ...]) -> Any:
        return x.reshape(shape)


def _host(value: Any) -> np.ndarray:
    """A stage output on the host (the device-to-host copy ends the timed call)."""
    if isinstance(value, np.ndarray):
        return value
    if hasattr(value, "detach"):
        return value.detach().float().cpu().numpy()
    return value.numpy()


def _tile(feeds: dict[str, np.ndarray], batch: int) -> dict[str, np.ndarray]:
    """Each feed's leading axis repeated ``batch`` times (item-major, as the engine batches sessions)."""
    return {k: np.ascontiguousarray(np.concatenate([v] * batch)) if batch > 1 else v for k, v in feeds.items()}


def _shape(x: Any) -> tuple[int, ...]:
    return tuple(x.shape()) if callable(getattr(x, "shape", None)) else tuple(x.shape)


def stateful_frame(work: Any, batch: int, run: Callable[..., dict[str, Any]], arrays: Any) -> Callable[[], dict[str, np.ndarray]]:
    """One stateful frame of ``batch`` sessions as a callable: the service engine's steps with ``arrays``' operations.

    ``run(graph, **feeds)`` returns the graph's outputs where ``arrays`` keeps them
    (numpy for ``HostArrays``, ``OrtValue`` s for ``DeviceArrays``, tensors for
    :class:`TorchArrays`); the history is put there once, here. The callable returns
    the head's outputs on the host.
    """
    from bench.workload import _bev_call

    frames = work.num_frames
    image = _tile(work.image_feeds(0), batch)
    head_rest = _tile({k: v for k, v in work.head_feeds(np.zeros(0)).items() if k != "bev"}, batch)
    if work.mode == "warp":
        bev_rest = _tile({k: v for k, v in work.bev_feeds(0, np.zeros(0)).items() if k != "frustum"}, batch)
        cached = [arrays.put(c["bev"][0]) for c in work.cached]  # (E, Hb, Wb) each
    else:
        # the bev call's other feeds do not depend on the frustum: any array of its shape names them
        same_shape = np.zeros_like(work.cached[0]["frustum"])
        bev_rest = _tile({k: v for k, v in _bev_call(work, same_shape).items() if k != "frustum"}, batch)
        cached = [arrays.put(c["frustum"][0]) for c in work.cached]  # (N, C, D, Wf) each

    def step() -> dict[str, np.ndarray]:
        frustum = run("image_stage", **image)["frustum"]  # (B, N, C, D, Wf)
        if work.mode == "warp":
            bev = run("bev_stage", frustum=frustum, **bev_rest)["bev"]  # (B, E, Hb, Wb)
            items = [x for b in range(batch) for x in [arrays.take(bev, b), *cached]]
            bevs = arrays.stack(items, (batch, frames))
        else:
            items = [x for b in range(batch) for x in [arrays.take(frustum, b), *cached]]
            bev = run("bev_stage", frustum=arrays.stack(items, (batch * frames,)), **bev_rest)["bev"]  # (B T, E, Hb, Wb)
            bevs = arrays.reshape(bev, (batch, frames) + _shape(bev)[1:])
        return {k: _host(v) for k, v in run("head", bev=bevs, **head_rest).items()}

    return step


def _ort_runner(model_dir: Path, variant: Variant, cfg: GpuBenchConfig, work: Any, batch: int) -> tuple[Callable, dict]:
    """A stateful frame on onnxruntime; with the dry run, the CPU provider in the GPU provider's place."""
    from resworld_runtime.device import DeviceArrays, HostArrays
    from resworld_runtime.loader import RuntimeOptions, load_model

    if cfg.dry_run:
        providers: tuple[str, ...] = ("CPUExecutionProvider",)
        provider_options: dict[str, dict[str, str]] = {}
    elif variant.provider == "TensorrtExecutionProvider":
        engines = Path(cfg.cache_dir).resolve() / "trt-engines" / model_dir.name
        engines.mkdir(parents=True, exist_ok=True)
        providers = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
        provider_options = {
            "TensorrtExecutionProvider": {
                "device_id": str(cfg.device_id), "trt_fp16_enable": "1" if variant.trt_fp16 else "0",
                "trt_engine_cache_enable": "1", "trt_engine_cache_path": str(engines),
                "trt_timing_cache_enable": "1", "trt_timing_cache_path": str(engines),
            },
            "CUDAExecutionProvider": {"device_id": str(cfg.device_id)},
        }
    else:
        providers = ("CUDAExecutionProvider", "CPUExecutionProvider")
        provider_options = {"CUDAExecutionProvider": {"device_id": str(cfg.device_id)}}
    options = RuntimeOptions(providers=providers, provider_options=provider_options, io_binding=variant.io_binding)
    runtime = load_model(model_dir, options)
    used = {g: s.get_providers() for g, s in runtime.sessions.items()}
    if not cfg.dry_run and any(variant.provider not in p for p in used.values()):
        raise RuntimeError(f"{variant.provider} did not take the graphs (sessions run on {used}); "
                           "its libraries are missing or the graphs are not supported")
    if variant.io_binding:
        # the glue graphs run on CUDA (TensorRT would build an engine for each): the data is on the same device
        glue = RuntimeOptions(providers=providers[-2:] if len(providers) > 1 else providers,
                              provider_options={k: v for k, v in provider_options.items() if k in providers[-2:]},
                              io_binding=True)
        return stateful_frame(work, batch, runtime.run_values, DeviceArrays(glue)), {"sessions": used}
    return stateful_frame(work, batch, runtime.run, HostArrays()), {"sessions": used}


def _torch_runner(bench_model: Any, variant: Variant, cfg: GpuBenchConfig, work: Any, batch: int,
                  modules: dict[str, Any]) -> tuple[Callable, dict]:
    """A stateful frame on PyTorch (CUDA; CPU in the dry run), the exporter's stage modules."""
    import torch

    from export import specs
    from export.exporter import stage_module

    device = "cpu" if cfg.dry_run else f"cuda:{cfg.device_id}"
    graph_specs = specs.graph_specs(bench_model.cfg)
    key = ("compile" if variant.compile else "eager", batch)
    if key not in modules:
        if "eager" not in modules:
            bench_model.torch_model.to(device)
            modules["eager"] = {name: stage_module(bench_model.torch_model, spec) for name, spec in graph_specs.items()}
        mods = modules["eager"]
        if variant.compile:
            backend = "eager" if cfg.dry_run else "inductor"
            mods = {name: torch.compile(m, backend=backend, dynamic=False) for name, m in mods.items()}
        modules[key] = mods
    mods = modules[key]
    arrays = TorchArrays(device)

    def run(graph: str, **feeds: Any) -> dict[str, Any]:
        spec = graph_specs[graph]
        args = [arrays.put(feeds[name]) for name in spec.input_names if name in feeds]
        with torch.inference_mode():
            out = mods[graph](*args)
        out = out if isinstance(out, tuple) else (out,)
        return dict(zip(spec.output_names, out))

    info = {"device": device, "compile_backend": ("eager" if cfg.dry_run else "inductor") if variant.compile else None}
    if not cfg.dry_run:
        info.update(cudnn_tf32=bool(torch.backends.cudnn.allow_tf32), matmul_tf32=bool(torch.backends.cuda.matmul.allow_tf32))
    return stateful_frame(work, batch, run, arrays), info


# --------------------------------------------------------------------------- the run


def _timing_dict(samples: list[float]) -> dict[str, Any]:
    from bench.timing import Timing

    t = Timing.from_samples(samples).to_dict()
    t["p99_ms"] = float(np.percentile(samples, 99))
    return t


def measure_config(name: str, cfg: GpuBenchConfig, started: float, log: Log) -> dict[str, Any]:
    """Export one config, then every variant at every batch, side by side per batch."""
    from bench.models import prepare_model
    from bench.timing import ratio_ci
    from bench.workload import build_workload
    from model.config import get_config

    checkpoint = cfg.tiny_checkpoint if name == "tiny" and cfg.tiny_checkpoint and Path(cfg.tiny_checkpoint).is_file() else None
    model_cfg = get_config(name)
    bench_model = prepare_model(model_cfg, cfg.cache_dir, "tiny-warp" if name == "tiny" else "official", 0, checkpoint, log)
    cpu_runtime = _cpu_runtime(bench_model.model_dir)
    work = build_workload(bench_model.cfg, cpu_runtime.run, 0)
    reference = {b: stateful_frame(work, b, cpu_runtime.run, _host_arrays())() for b in cfg.batches}
    del cpu_runtime
    out: dict[str, Any] = {"config": name, "model": bench_model.describe(), "batches": []}
    modules: dict[Any, Any] = {}
    for batch in cfg.batches:
        rows: dict[str, dict[str, Any]] = {}
        steps: dict[str, Callable] = {}
        for variant in VARIANTS:
            row: dict[str, Any] = {"variant": variant.name}
            rows[variant.name] = row
            if variant.batches is not None and batch not in variant.batches:
                row["skipped"] = f"not timed at batch {batch} (compile time)"
                continue
            if time.perf_counter() - started > cfg.budget_s:
                row["skipped"] = f"not started: the run's {cfg.budget_s:g} s budget was spent"
                continue
            t0 = time.perf_counter()
            try:
                if variant.engine == "ort":
                    step, row["info"] = _ort_runner(bench_model.model_dir, variant, cfg, work, batch)
                else:
                    step, row["info"] = _torch_runner(bench_model, variant, cfg, work, batch, modules)
                plans = step()  # the first call: TensorRT builds its engines, torch.compile compiles
                row["first_call_s"] = time.perf_counter() - t0
                for _ in range(cfg.warmup):
                    plans = step()
                row["max_abs_diff_vs_cpu"] = max(float(np.abs(plans[k] - reference[batch][k]).max()) for k in plans)
                steps[variant.name] = step
                log(f"bench gpu: {name} batch {batch} {variant.name}: ready in {row['first_call_s']:.1f} s")
            except Exception as exc:  # one variant failing (a provider missing) is a row, not the end of the run
                row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"
                log(f"bench gpu: {name} batch {batch} {variant.name}: {row['error']}")
        samples: dict[str, list[float]] = {v: [] for v in steps}
        rounds = 1 if cfg.dry_run else cfg.rounds
        for r in range(rounds):
            names = list(steps)
            shift = r % max(1, len(names))
            for v in names[shift:] + names[:shift]:  # a different variant goes first each round
                t = time.perf_counter()
                try:
                    steps[v]()
                except Exception as exc:  # recorded; the variant leaves the rounds
                    rows[v]["error"] = f"round {r}: {type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"
                    del steps[v], samples[v]
                    continue
                samples[v].append((time.perf_counter() - t) * 1e3)
        for v, values in samples.items():
            rows[v]["timing"] = _timing_dict(values)
        torch_medians = {v: rows[v]["timing"]["median_ms"] for v in TORCH_VARIANTS if "timing" in rows[v]}
        best = min(torch_medians, key=torch_medians.get) if torch_medians else None
        for v, row in rows.items():
            if "timing" in row and best is not None:
                row["x_vs_best_torch"] = torch_medians[best] / row["timing"]["median_ms"]
                ci = ratio_ci(rows[best]["timing"], row["timing"])
                row["x_vs_best_torch_ci95"] = list(ci) if ci else None
        out["batches"].append({"batch": batch, "best_torch": best, "rows": list(rows.values())})
        steps.clear()
    bench_model.torch_model.to("cpu")
    modules.clear()
    _free_gpu(cfg)
    return out


def _cpu_runtime(model_dir: Path):
    from resworld_runtime.loader import RuntimeOptions, load_model

    return load_model(model_dir, RuntimeOptions())


def _host_arrays():
    from resworld_runtime.device import HostArrays

    return HostArrays()


def _free_gpu(cfg: GpuBenchConfig) -> None:
    import gc

    gc.collect()
    if not cfg.dry_run:
        import torch

        torch.cuda.empty_cache()


def run(cfg: GpuBenchConfig, log: Log = print) -> dict[str, Any]:
    """Check the machine, then measure every config; the JSON-ready result (``RuntimeError`` without a GPU, unless dry)."""
    from bench.machine import describe

    started = time.perf_counter()
    check = gpu_check()
    if check["problems"] and not cfg.dry_run:
        raise RuntimeError("no GPU run possible here: " + "; ".join(check["problems"]))
    if not cfg.dry_run:
        check["preloaded"] = preload_gpu_libraries()
    doc: dict[str, Any] = {
        "generated_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "ran_on_gpu": not cfg.dry_run,
        "dry_run": cfg.dry_run,
        "config": cfg.to_json(),
        "gpu": check,
        "host": describe(os.cpu_count() or 1),
        "variants": [asdict(v) for v in VARIANTS],
        "estimate_s": dict(ESTIMATE_S),
        "configs": [],
    }
    for name in cfg.configs:
        doc["configs"].append(measure_config(name, cfg, started, log))
    doc["duration_s"] = time.perf_counter() - started
    return doc


def pending_doc(cfg: GpuBenchConfig = GpuBenchConfig()) -> dict[str, Any]:
    """The page's content before any GPU run: the plan and the estimate, no measurements."""
    return {"generated_at": None, "ran_on_gpu": False, "dry_run": False, "config": cfg.to_json(), "gpu": None, "host": None,
            "variants": [asdict(v) for v in VARIANTS], "estimate_s": dict(ESTIMATE_S), "configs": [], "duration_s": None}


# --------------------------------------------------------------------------- the report


def _ms(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:.2f}" if x < 10 else f"{x:.1f}" if x < 100 else f"{x:.0f}"


def markdown(doc: dict[str, Any], command: str) -> str:
    """docs/BENCHMARKS-GPU.md."""
    est = doc["estimate_s"]
    lines = ["# GPU benchmarks: onnxruntime CUDA and TensorRT against PyTorch", ""]
    if doc["dry_run"]:
        lines += ["**Dry run on the CPU**: every provider replaced by the CPU one, one round. These numbers check the "
                  "code path and measure nothing.", ""]
    elif not doc["ran_on_gpu"]:
        lines += ["**Not yet run on a GPU.** This page holds the plan; `make bench-gpu` on a machine with an NVIDIA "
                  "GPU replaces it with the measurements.", ""]
    lines += [
        f"Command: `{command}` (`make bench-gpu` makes the GPU virtual environment `.venv-gpu` first: `torch==2.13.0` "
        "(the CUDA build the package registry serves on Linux), `onnxruntime-gpu`, `tensorrt` and this project; the "
        "host's `.venv` and its CPU torch are not touched).",
        "",
        f"Expected length: about {sum(est.values()) / 60:.0f} minutes, an estimate until run, made up as:",
        "",
    ]
    lines += [f"- {what}: {s:.0f} s" for what, s in est.items()]
    cfg = doc["config"]
    lines += [
        "",
        f"Measurements not started within {cfg['budget_s']:g} s of the run's start are skipped and marked so "
        f"(`--budget-s`); TensorRT engines are cached in `{cfg['cache_dir']}/trt-engines`, so a rerun is quicker.",
        "",
        "What is timed: one *stateful frame* (the service's per-frame work: the new frame's image stage, the bev "
        "stage, the head; the history cached), host wall clock from the call to the trajectories on the host, "
        f"warm-up ({cfg['warmup']} calls after the first) excluded, {cfg['rounds']} rounds with one call of each "
        "variant per round in rotating order. IO binding keeps the history on the GPU as `OrtValue`s "
        "(`resworld_runtime.device.DeviceArrays`); the PyTorch variants keep it as CUDA tensors. *x best torch* is the "
        "best PyTorch median over the variant's (above 1: faster than PyTorch), with a bootstrap 95 % interval over "
        "the paired rounds. *max diff* is the largest difference of the head's outputs to onnxruntime on the CPU "
        "(fp16 moves it most). Batch B is B sessions' frames in one call, the history of each cached.",
        "",
    ]
    if doc["gpu"]:
        g = doc["gpu"]
        lines += [f"GPU: {g.get('gpu') or g.get('nvidia_smi') or 'none (dry run)'}; torch {g.get('torch')} (CUDA "
                  f"{g.get('torch_cuda')}), onnxruntime {g.get('onnxruntime')} (providers "
                  f"{', '.join(g.get('onnxruntime_providers') or [])}), TensorRT {g.get('tensorrt') or '-'}. Host: "
                  f"{(doc['host'] or {}).get('cpu_model')}. Run on {doc['generated_at']} in {doc['duration_s']:.0f} s.", ""]
    if not doc["configs"]:
        lines += ["| config | batch | variant | median ms | p99 ms | x best torch | max diff | first call s |",
                  "|---|---|---|---|---|---|---|---|"]
        for name in cfg["configs"]:
            for batch in cfg["batches"]:
                for v in doc["variants"]:
                    if v["batches"] is None or batch in v["batches"]:
                        lines.append(f"| {name} | {batch} | {v['name']} | - | - | - | - | - |")
        lines.append("")
        return "\n".join(lines)
    for c in doc["configs"]:
        m = c["model"]
        lines += [f"## {c['config']} ({m['temporal_mode']} mode, {m['parameters'] / 1e6:.1f} M parameters, {m['weights_source']})", "",
                  "| batch | variant | median ms | p99 ms | per frame ms | x best torch | 95 % interval | max diff | first call s | note |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for b in c["batches"]:
            for r in b["rows"]:
                t = r.get("timing")
                note = r.get("error") or r.get("skipped") or ("best PyTorch" if r["variant"] == b["best_torch"] else "")
                ci = r.get("x_vs_best_torch_ci95")
                lines.append(
                    f"| {b['batch']} | {r['variant']} | {_ms(t and t['median_ms'])} | {_ms(t and t['p99_ms'])} | "
                    f"{_ms(t and t['median_ms'] / b['batch'])} | "
                    f"{'-' if r.get('x_vs_best_torch') is None else format(r['x_vs_best_torch'], '.2f')} | "
                    f"{'-' if not ci else f'[{ci[0]:.2f}, {ci[1]:.2f}]'} | "
                    f"{'-' if r.get('max_abs_diff_vs_cpu') is None else format(r['max_abs_diff_vs_cpu'], '.1e')} | "
                    f"{'-' if r.get('first_call_s') is None else format(r['first_call_s'], '.1f')} | {note} |")
        lines.append("")
    return "\n".join(lines)


PAGE_SECTION = "gpu"  # the owned section of docs/BENCHMARKS.md that points to the GPU page


def summary_section(doc: dict[str, Any]) -> str:
    """The short "GPU" section of docs/BENCHMARKS.md: what the GPU page holds, its batch-1 headline once run."""
    lines = ["## GPU", "",
             "`make bench-gpu` times the stateful frame on one NVIDIA GPU: onnxruntime's CUDA provider (IO binding, "
             "history on the device; and with host copies), TensorRT fp16 and fp32, PyTorch eager and `torch.compile`, "
             "tiny and official, batch 1 and 8, in a virtual environment of its own (`.venv-gpu`): "
             "[BENCHMARKS-GPU.md](BENCHMARKS-GPU.md) and `docs/benchmarks-gpu.json`. `resworld bench gpu --dry-run` "
             "runs the same code on the CPU (tests/bench/test_gpu_dry_run.py).", ""]
    if not doc["ran_on_gpu"]:
        lines += ["Not yet run on a GPU.", ""]
        return "\n".join(lines)
    lines += [f"On {doc['gpu'].get('gpu')}, batch 1, median ms per frame (x best PyTorch):", "",
              "| config | batch | " + " | ".join(v["name"] for v in doc["variants"]) + " |",
              "|---|---|" + "---|" * len(doc["variants"])]
    for c in doc["configs"]:
        first = next((b for b in c["batches"] if b["batch"] == 1), None)
        if first is None:
            continue
        rows = {r["variant"]: r for r in first["rows"]}
        cells = []
        for v in doc["variants"]:
            r = rows.get(v["name"], {})
            t = r.get("timing")
            cells.append("-" if not t else f"{_ms(t['median_ms'])} ({r.get('x_vs_best_torch', 0):.2f}x)")
        lines.append(f"| {c['config']} | 1 | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------- the command


def _ints(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one integer")
    return values


def _configs(text: str) -> tuple[str, ...]:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    unknown = [n for n in names if n not in CONFIGS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"--configs: unknown {unknown}; choose from {', '.join(CONFIGS)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``resworld bench gpu``."""
    d = GpuBenchConfig()
    parser.add_argument("--configs", type=_configs, default=d.configs, help="comma-separated (default tiny,official)")
    parser.add_argument("--batches", type=_ints, default=d.batches, help="batch sizes (default 1,8)")
    parser.add_argument("--rounds", type=int, default=d.rounds, help="timed rounds (default %(default)s)")
    parser.add_argument("--warmup", type=int, default=d.warmup, help="untimed calls after the first (default %(default)s)")
    parser.add_argument("--budget-s", type=float, default=d.budget_s,
                        help="skip measurements not started by then, s (default %(default)s)")
    parser.add_argument("--cache-dir", type=Path, default=d.cache_dir, help="exports and TensorRT engines (default %(default)s)")
    parser.add_argument("--checkpoint", type=Path, default=d.tiny_checkpoint, help="tiny weights (default %(default)s)")
    parser.add_argument("--device-id", type=int, default=d.device_id, help="CUDA device (default %(default)s)")
    parser.add_argument("--dry-run", action="store_true", help="everything on the CPU, one round: checks the code, measures nothing")
    parser.add_argument("--json", type=Path, default=None, help="write the run here (and its Markdown beside it)")
    parser.add_argument("--write-docs", action="store_true", help=f"write {DOCS_MARKDOWN} and {DOCS_JSON} (not with --dry-run)")


def command_line(args: argparse.Namespace) -> str:
    d = GpuBenchConfig()
    parts = ["resworld", "bench", "gpu"]
    for flag, name, default in (("--configs", "configs", d.configs), ("--batches", "batches", d.batches)):
        if tuple(getattr(args, name)) != default:
            parts += [flag, ",".join(map(str, getattr(args, name)))]
    for flag, name in (("--rounds", "rounds"), ("--warmup", "warmup"), ("--budget-s", "budget_s"), ("--device-id", "device_id")):
        if getattr(args, name) != getattr(d, name):
            parts += [flag, f"{getattr(args, name):g}"]
    if Path(args.cache_dir) != d.cache_dir:
        parts += ["--cache-dir", str(args.cache_dir)]
    if args.checkpoint != d.tiny_checkpoint:
        parts += ["--checkpoint", str(args.checkpoint)]
    if args.dry_run:
        parts.append("--dry-run")
    if args.write_docs:
        parts.append("--write-docs")
    if args.json is not None:
        parts += ["--json", str(args.json)]
    return shlex.join(parts)


def write(doc: dict[str, Any], command: str, json_path: Path, markdown_path: Path) -> None:
    doc = {**doc, "command": command}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    markdown_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    markdown_path.write_text(markdown(doc, command))


def run_command(args: argparse.Namespace) -> int:
    """``resworld bench gpu``: check, export, measure, write."""
    say = lambda line: print(f"resworld bench gpu: error: {line}", file=sys.stderr)  # noqa: E731
    if args.write_docs and args.dry_run:
        say("--write-docs: a dry run measures nothing; it cannot rewrite docs/")
        return 2
    if args.json is not None and Path(args.json).resolve().parent == DOCS_JSON.parent.resolve():
        say(f"--json {args.json}: docs/ is written with --write-docs only")
        return 2
    try:
        cfg = GpuBenchConfig(configs=tuple(args.configs), batches=tuple(args.batches), rounds=args.rounds, warmup=args.warmup,
                             dry_run=args.dry_run, cache_dir=Path(args.cache_dir), tiny_checkpoint=args.checkpoint,
                             device_id=args.device_id, budget_s=args.budget_s)
    except ValueError as exc:
        say(str(exc))
        return 2
    if args.dry_run:
        cfg = replace(cfg, rounds=1, warmup=0)
    command = command_line(args)
    try:
        doc = run(cfg, log=lambda line: print(line, file=sys.stderr, flush=True))
    except RuntimeError as exc:
        say(str(exc))
        return 2
    if args.write_docs:
        json_path, markdown_path = DOCS_JSON, DOCS_MARKDOWN
    elif args.json is not None:
        json_path, markdown_path = Path(args.json), Path(args.json).with_suffix(".md")
    else:
        folder = Path(tempfile.mkdtemp(prefix="bench-gpu-"))
        json_path, markdown_path = folder / "benchmarks-gpu.json", folder / "BENCHMARKS-GPU.md"
    write(doc, command, json_path, markdown_path)
    print(f"wrote {json_path} and {markdown_path}", file=sys.stderr)
    if args.write_docs:
        from bench.report import write_owned_section

        write_owned_section(BENCHMARKS_PAGE, PAGE_SECTION, summary_section(doc))
        print(f"wrote the {PAGE_SECTION!r} section of {BENCHMARKS_PAGE}", file=sys.stderr)
    failed = [(c["config"], b["batch"], r["variant"]) for c in doc["configs"] for b in c["batches"] for r in b["rows"] if "error" in r]
    if failed:
        print("resworld bench gpu: failed (see the page's notes): " + "; ".join(f"{c} batch {b} {v}" for c, b, v in failed),
              file=sys.stderr)
    # TensorRT may be missing or refuse a graph (a row that says why); the CUDA provider and eager PyTorch may not
    return 1 if any(v in CORE_VARIANTS for _, _, v in failed) else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="resworld bench gpu", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_command(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
