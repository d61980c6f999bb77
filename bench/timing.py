"""Repeated-call timing: warm-up excluded, median reported, spread kept; bootstrap intervals.

A ratio of two timings taken side by side (alternating rounds, ``BenchContext.
measure_side_by_side``) gets its confidence interval by resampling whole rounds:
round ``i`` of the numerator stays paired with round ``i`` of the denominator, so
a burst of load that slowed both in one round moves both in every resample.
"""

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
    samples_ms: tuple[float, ...] = ()  # in the order taken (round order for side-by-side timings)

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
            samples_ms=tuple(float(x) for x in samples_ms),
        )

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["samples_ms"] = list(self.samples_ms)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Timing":
        return cls(**{**d, "samples_ms": tuple(d.get("samples_ms") or ())})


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


BOOTSTRAP_RESAMPLES = 2000
CONFIDENCE = 0.95


def bootstrap_ci(
    statistic: Callable[[np.ndarray], np.ndarray],
    rounds: np.ndarray,
    resamples: int = BOOTSTRAP_RESAMPLES,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> tuple[float, float] | None:
    """Percentile bootstrap interval of ``statistic`` over the rows (rounds) of ``rounds``.

    ``statistic`` maps a (resamples, n, ...) stack of resampled rounds to one value per
    resample. None with fewer than 3 rounds: no interval means anything there.
    """
    rounds = np.asarray(rounds, dtype=np.float64)
    n = len(rounds)
    if n < 3:
        return None
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n, size=(resamples, n))
    values = statistic(rounds[picks])
    tail = (1.0 - confidence) / 2.0
    return float(np.quantile(values, tail)), float(np.quantile(values, 1.0 - tail))


def ratio_ci(numerator: Timing | dict | None, denominator: Timing | dict | None, **kwargs: Any) -> tuple[float, float] | None:
    """Interval of median(numerator) / median(denominator) over paired rounds (None without samples)."""
    if numerator is None or denominator is None:
        return None
    a = np.asarray(_samples(numerator), dtype=np.float64)
    b = np.asarray(_samples(denominator), dtype=np.float64)
    n = min(len(a), len(b))
    if n < 3:
        return None
    pairs = np.stack([a[:n], b[:n]], axis=1)  # (rounds, 2)
    return bootstrap_ci(lambda r: np.median(r[..., 0], axis=1) / np.median(r[..., 1], axis=1), pairs, **kwargs)


def independent_ratio_ci(
    numerator: Timing | dict | None, denominator: Timing | dict | None, **kwargs: Any
) -> tuple[float, float] | None:
    """Interval of median(numerator) / median(denominator) for timings taken in different
    processes (no pairing): each side's calls are resampled on their own."""
    if numerator is None or denominator is None:
        return None
    a = np.asarray(_samples(numerator), dtype=np.float64)
    b = np.asarray(_samples(denominator), dtype=np.float64)
    if min(len(a), len(b)) < 3:
        return None
    seed = int(kwargs.pop("seed", 0))
    rng = np.random.default_rng([seed, 1])
    resamples = int(kwargs.get("resamples", BOOTSTRAP_RESAMPLES))
    picks_b = rng.integers(0, len(b), size=(resamples, len(b)))
    medians_b = np.median(b[picks_b], axis=1)
    return bootstrap_ci(lambda r: np.median(r, axis=1) / medians_b, a, seed=seed, **kwargs)


def rate_ci(work: float, timing: Timing | dict | None, **kwargs: Any) -> tuple[float, float] | None:
    """Interval of ``work`` / median(timing) (e.g. FLOPs per ms), resampling the timing's calls."""
    if timing is None:
        return None
    samples = np.asarray(_samples(timing), dtype=np.float64)
    if len(samples) < 3:
        return None
    return bootstrap_ci(lambda r: work / np.median(r, axis=1), samples, **kwargs)


def _samples(t: Timing | dict) -> tuple[float, ...]:
    return tuple(t.samples_ms) if isinstance(t, Timing) else tuple(t.get("samples_ms") or ())
