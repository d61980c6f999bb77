"""Repeated-call timing: warm-up excluded, median reported, spread kept."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Timing:
    """Wall-clock statistics of ``repeats`` calls of one function, milliseconds."""

    median_ms: float
    min_ms: float
    p25_ms: float
    p75_ms: float
    repeats: int

    @classmethod
    def from_samples(cls, samples_ms: list[float]) -> "Timing":
        assert samples_ms, "no samples"
        a = np.asarray(samples_ms, dtype=np.float64)
        return cls(
            median_ms=float(np.median(a)),
            min_ms=float(a.min()),
            p25_ms=float(np.percentile(a, 25)),
            p75_ms=float(np.percentile(a, 75)),
            repeats=len(samples_ms),
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def measure(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> Timing:
    """Call ``fn`` ``warmup`` times untimed, then ``repeats`` times timed, one call per sample."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
    return Timing.from_samples(samples)


def ratio(numerator: float | None, denominator: float | None) -> float | None:
    """``numerator / denominator``; None when either is missing or the denominator is 0."""
    if numerator is None or denominator is None or denominator == 0:
        return None
    return float(numerator) / float(denominator)
