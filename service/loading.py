"""From settings and a manifest to a started :class:`service.engine.Engine`.

``lifespan`` runs :func:`load_engine` in the background and hands the engine to
:class:`service.planner.PlanService` (``attach``); tests that want another engine
build one themselves and pass it in.
"""

from __future__ import annotations

import logging
from typing import Callable

from resworld_runtime.loader import RuntimeOptions, load_model
from resworld_runtime.manifest import Manifest
from service.engine import Engine
from service.settings import Settings
from service.types import BatchStats

log = logging.getLogger("resworld.service")

# the official input size: from here up, onnxruntime's CPU arena keeps gigabytes of warm-up peak
ARENA_OFF_FROM_PIXELS = 256 * 704


def cpu_mem_arena(settings: Settings, manifest: Manifest) -> bool:
    """The ``enable_cpu_mem_arena`` setting, or the model's default when it is unset."""
    if settings.enable_cpu_mem_arena is not None:
        return settings.enable_cpu_mem_arena
    return manifest.image_height * manifest.image_width < ARENA_OFF_FROM_PIXELS


def runtime_options(settings: Settings, manifest: Manifest) -> RuntimeOptions:
    """The onnxruntime options ``settings`` ask for this model."""
    s = settings
    return RuntimeOptions(
        intra_op_threads=s.intra_op_threads,
        inter_op_threads=s.inter_op_threads,
        graph_optimization=s.graph_optimization,
        allow_spinning=s.allow_spinning,
        verify_hashes=s.verify_hashes,
        providers=tuple(s.providers),
        provider_options=s.provider_options,
        io_binding=s.io_binding,
        enable_cpu_mem_arena=cpu_mem_arena(s, manifest),
        arena_extend_strategy=s.arena_extend_strategy,
    )


def open_engine(settings: Settings, manifest: Manifest, on_batch: Callable[[BatchStats], None] | None = None) -> Engine:
    """Build the onnxruntime sessions and the engine around them (blocking; not started, not warmed up)."""
    s = settings
    runtime = load_model(s.model_dir, runtime_options(s, manifest))
    return Engine(
        runtime,
        max_batch_size=s.max_batch_size,
        max_queue_delay_s=s.max_queue_delay_ms / 1e3,
        max_queue_size=s.max_queue_size,
        retry_after_s=s.retry_after_s,
        on_batch=on_batch,
    )


def warm_up(settings: Settings, engine: Engine) -> None:
    """Run the batch sizes a server sees first (1 and the largest), then start the batching thread."""
    if settings.warmup:
        engine.warm_up((1, settings.max_batch_size))
    engine.start()
