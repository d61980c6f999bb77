"""One benchmark run: options, the shared context, the sections in order, the ratios.

Every section is a module with ``run(ctx) -> dict`` (JSON-ready) and
``markdown(result) -> list[str]``. A section that fails is recorded (its error in
``errors``) and the run goes on, so that one broken measurement never hides the
others.
"""

from __future__ import annotations

import importlib
import resource
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from bench.machine import cpu_seconds, describe, foreign_cpu_share, load_average
from bench.timing import Timing, measure

# name -> (module, title); run order: the sections that share exports and timings come first
SECTIONS: dict[str, tuple[str, str]] = {
    "stages": ("bench.stages", "1. onnxruntime vs PyTorch eager"),
    "torch_best": ("bench.torch_best", "1b. onnxruntime vs the best PyTorch (threads, OpenMP wait policy, torch.compile)"),
    "stateful": ("bench.stateful", "2. Stateful vs stateless per-frame cost"),
    "overhead": ("bench.service", "3. Service overhead at concurrency 1"),
    "concurrency": ("bench.service", "4. Concurrency sweep and dynamic batching"),
    "roofline": ("bench.roofline", "5. Matmul peak, FLOPs and the profile"),
    "tuning": ("bench.stages", "5b. onnxruntime session settings"),
    "precision": ("bench.precision", "6. Precision: int8, fp16, bf16 vs fp32"),
    "memory": ("bench.service", "7. Memory per session"),
}

Log = Callable[[str], None]


@dataclass(frozen=True)
class BenchOptions:
    """What one run measures and how hard.

    Args:
        smoke: tiny sizes, one repetition, no official config (about a minute).
        threads: PyTorch threads = onnxruntime intra-op threads = server threads.
        repeats: timed calls per measurement (median reported); warm-up excluded.
        warmup: untimed calls before each measurement.
        budget_s: a measurement stops early after this long (at least 3 samples).
        min_time_s: side-by-side measurements keep alternating at least this long, so
            that fast calls get many samples (``BenchContext.measure_side_by_side``).
        cache_dir: exports, quantised graphs and synthetic data are kept here.
        sections: which sections to run (``SECTIONS`` keys).
        tiny_checkpoint: weights of the tiny model (None: seeded random init).
        seed: random init and input seed.
        ort_config: onnxruntime session config entries added to every session of the run,
            the servers' included (e.g. ``(("session.intra_op.allow_spinning", "0"),)``).
    """

    smoke: bool = False
    threads: int = 1
    repeats: int = 10
    warmup: int = 2
    budget_s: float = 20.0
    min_time_s: float = 3.0
    cache_dir: Path = Path("artifacts/bench")
    sections: tuple[str, ...] = tuple(SECTIONS)
    tiny_checkpoint: Path | None = None
    seed: int = 0
    ort_config: tuple[tuple[str, str], ...] = ()

    @classmethod
    def create(cls, smoke: bool, threads: int, repeats: int | None = None, **kwargs: Any) -> "BenchOptions":
        if smoke:
            return cls(smoke=True, threads=threads, repeats=repeats or 1, warmup=1, budget_s=5.0, min_time_s=0.0, **kwargs)
        return cls(smoke=False, threads=threads, repeats=repeats or 10, warmup=2, **kwargs)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["cache_dir"] = str(self.cache_dir)
        out["tiny_checkpoint"] = str(self.tiny_checkpoint) if self.tiny_checkpoint else None
        out["ort_config"] = dict(self.ort_config)
        return out


@dataclass
class BenchContext:
    """What the sections share: options, the log, and everything built once per run."""

    options: BenchOptions
    log: Log = print
    _models: dict[str, Any] = field(default_factory=dict)
    _runtimes: dict[tuple, Any] = field(default_factory=dict)
    _workloads: dict[str, Any] = field(default_factory=dict)
    stage_timings: dict[str, dict[str, Timing]] = field(default_factory=dict)  # model -> graph -> onnxruntime
    torch_stage_timings: dict[str, dict[str, Timing]] = field(default_factory=dict)
    results: dict[str, Any] = field(default_factory=dict)
    memo: dict[Any, Any] = field(default_factory=dict)  # anything else built once per run (rendered frames, ...)

    @property
    def smoke(self) -> bool:
        return self.options.smoke

    @property
    def threads(self) -> int:
        return self.options.threads

    def configs(self) -> list[str]:
        """The configs of the ORT-vs-PyTorch and roofline sections: tiny, and official unless smoke."""
        return ["tiny"] if self.smoke else ["tiny", "official"]

    def measure(self, fn: Callable[[], Any], repeats: int | None = None) -> Timing:
        """A timing under the run's repeats/warm-up; stops early past ``budget_s`` (>= 3 samples)."""
        reps = repeats or self.options.repeats
        start = time.perf_counter()
        first = measure(fn, 1, self.options.warmup)
        samples = [first.median_ms]
        while len(samples) < reps:
            if len(samples) >= 3 and time.perf_counter() - start > self.options.budget_s:
                break
            samples.append(measure(fn, 1, 0).median_ms)
        return Timing.from_samples(samples)

    def measure_side_by_side(self, fns: dict[str, Callable[[], Any]]) -> dict[str, Timing]:
        """Timings of several functions taken in alternating rounds (one call of each per round,
        the order rotating), so that a burst of load from elsewhere hits all of them alike.

        Runs at least ``repeats`` rounds and, past those, until ``min_time_s`` has passed;
        stops early once ``budget_s`` per function is spent (with at least 3 rounds).
        """
        names = list(fns)
        for name in names:
            for _ in range(self.options.warmup):
                fns[name]()
        samples: dict[str, list[float]] = {name: [] for name in names}
        start = time.perf_counter()
        rounds = 0
        while True:
            elapsed = time.perf_counter() - start
            if rounds >= max(1, self.options.repeats) and elapsed >= self.options.min_time_s:
                break
            if rounds >= 3 and elapsed > self.options.budget_s * len(names):
                break
            shift = rounds % len(names)
            for name in names[shift:] + names[:shift]:
                samples[name].append(measure(fns[name], 1, 0).median_ms)
            rounds += 1
        return {name: Timing.from_samples(values) for name, values in samples.items()}

    # ------------------------------------------------------------------ shared resources

    def model_name(self, config: str, mode: str | None = None) -> str:
        if config == "official":
            return "official" if mode in (None, "project") else f"official-{mode}"
        return f"{config}-{mode or 'warp'}"

    def model(self, config: str, mode: str | None = None):
        """The export + PyTorch model of ``config`` (tiny: warp unless ``mode``; official: project)."""
        from bench.models import prepare_model
        from model.config import get_config

        name = self.model_name(config, mode)
        if name not in self._models:
            cfg = get_config(config)
            if mode is not None:
                cfg = cfg.replace(flags__temporal_mode=mode)
            checkpoint = None
            if config == "tiny" and self.options.tiny_checkpoint is not None:
                ckpt_mode = _checkpoint_mode(self.options.tiny_checkpoint)
                checkpoint = self.options.tiny_checkpoint if ckpt_mode == cfg.flags.temporal_mode else None
            self._models[name] = prepare_model(cfg, self.options.cache_dir, name, self.options.seed, checkpoint, self.log)
        return self._models[name]

    def runtime(self, name: str, graph_optimization: str = "all", threads: int | None = None, extra: tuple = ()):
        """onnxruntime sessions of an export (``extra``: session config entries as pairs)."""
        from bench.models import ort_runtime

        key = (name, graph_optimization, threads or self.threads, extra)
        if key not in self._runtimes:
            self._runtimes[key] = ort_runtime(
                self._models[name].model_dir, threads or self.threads, graph_optimization, self.ort_config(dict(extra))
            )
        return self._runtimes[key]

    def release_runtimes(self) -> None:
        """Drop every cached onnxruntime session (their arenas keep each graph's peak activations)."""
        import gc

        self._runtimes.clear()
        gc.collect()

    def ort_config(self, extra: dict[str, str] | None = None) -> dict[str, str]:
        """The run's onnxruntime session entries, then ``extra`` (a variant's own)."""
        return {**dict(self.options.ort_config), **(extra or {})}

    def workload(self, name: str):
        """One k + 1 frame sample of model ``name`` with its cached history (built with onnxruntime)."""
        from bench.workload import build_workload

        if name not in self._workloads:
            self._workloads[name] = build_workload(self._models[name].cfg, self.runtime(name).run, self.options.seed)
        return self._workloads[name]

    def flops(self, name: str, graph: str):
        """``bench.flops.count_flops`` of one graph of model ``name`` at batch 1 (cached)."""
        from bench.flops import count_flops

        key = ("flops", name, graph)
        if key not in self.memo:
            bm = self._models[name]
            self.memo[key] = count_flops(bm.model_dir / bm.manifest.graphs[graph].file, batch=1)
        return self.memo[key]

    def models_used(self) -> dict[str, Any]:
        return {name: m.describe() for name, m in self._models.items()}


def _checkpoint_mode(path: Path) -> str | None:
    try:
        from model.checkpoint import read_checkpoint

        cfg, _, _ = read_checkpoint(path)
        return cfg.flags.temporal_mode
    except Exception:  # an unreadable checkpoint is reported where it is loaded
        return None


def run_suite(
    options: BenchOptions, log: Log = print, on_section: Callable[[dict[str, Any]], None] | None = None
) -> tuple[dict[str, Any], BenchContext]:
    """Run the selected sections in order -> the JSON document and the context.

    ``on_section`` gets the document so far after every section (the CLI writes it, so
    that a run stopped half-way still leaves its finished sections on disk).
    """
    import torch

    from bench.report import ratios_and_targets

    torch.set_num_threads(options.threads)
    ctx = BenchContext(options, log)
    started = time.time()
    machine = describe(options.threads)
    cpu_at_start = cpu_seconds()
    errors: dict[str, str] = {}
    durations: dict[str, float] = {}
    peak_rss: dict[str, int] = {}  # MiB of this process after each section (servers and quantiser are children)

    def document(complete: bool) -> dict[str, Any]:
        machine["load_average_at_end"] = load_average()  # at the last write: the run's end once complete
        # the load average counts this run's own servers and clients; the CPU time others used does not
        machine["foreign_cpu_share"] = foreign_cpu_share(cpu_at_start, cpu_seconds(), time.time() - started, machine["usable_cpus"] or 1)
        ratios, targets = ratios_and_targets(ctx.results, options.smoke)
        return {
            "smoke": options.smoke,
            "complete": complete,
            "generated_at": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started)),
            "duration_s": round(time.time() - started, 1),
            "machine": machine,
            "options": options.to_dict(),
            "models": ctx.models_used(),
            "ratios": ratios,
            "targets": targets,
            "sections": dict(ctx.results),
            "section_durations_s": dict(durations),
            "peak_rss_mib_after_section": dict(peak_rss),
            "errors": dict(errors),
        }

    for name in SECTIONS:
        if name not in options.sections:
            continue
        module_name, title = SECTIONS[name]
        log(f"== {title}")
        start = time.perf_counter()
        try:
            module = importlib.import_module(module_name)
            ctx.results[name] = getattr(module, f"run_{name}")(ctx)
        except Exception as exc:  # a failed section is reported, the others still run
            errors[name] = f"{type(exc).__name__}: {exc}"
            log(f"section {name} failed:\n{traceback.format_exc()}")
        durations[name] = round(time.perf_counter() - start, 1)
        peak_rss[name] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)  # KiB on Linux
        if on_section is not None:
            on_section(document(complete=False))
    return document(complete=True), ctx
