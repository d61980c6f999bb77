"""The load tester's numbers: per-request records, window statistics, the stability rule.

Pure functions on plain data, so that they can be tested on synthetic latencies:

* :func:`percentile` / :func:`latency_summary`: linear interpolation between closest
  ranks (numpy's default), in milliseconds;
* :func:`summarize`: one :class:`WindowStats` from the records that completed in a
  window;
* :func:`is_stable`: perf_analyzer's rule: the last ``n`` windows are stable when,
  for throughput and for p50 latency each, ``max / min - 1 <= threshold``.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

PERCENTILES: tuple[int, ...] = (50, 90, 95, 99)
# reply timing fields (service.schemas.Timing) in the order the report shows them
SERVER_FIELDS: tuple[str, ...] = ("decode_ms", "queue_ms", "image_ms", "bev_ms", "head_ms", "total_ms")


@dataclass(frozen=True)
class RequestRecord:
    """One request as the load tester saw it. Times are ``time.perf_counter()`` seconds.

    ``error`` is None for a success, else a kind: ``"503:queue_full"`` (status and the
    service's error code), ``"ws:out_of_order"`` (a refused websocket message), or an
    exception class name (``"ConnectError"``, ``"ReadTimeout"``).
    """

    session: int
    sent: float
    done: float
    error: str | None = None
    due: float | None = None  # when the schedule wanted it sent (fixed rate / request rate)
    server: dict[str, float] | None = None  # the reply's timing (SERVER_FIELDS + batch_size)
    stand_ins: int = 0  # history slots the service filled with the current frame
    status: int | None = None  # HTTP status (200 on success); None for transport errors and websockets
    retry_after_s: float | None = None  # the reply's Retry-After, parsed

    @property
    def latency_s(self) -> float:
        return self.done - self.sent

    @property
    def ok(self) -> bool:
        return self.error is None


@dataclass
class WindowStats:
    """Statistics of one measurement window (or of several merged). Latencies in ms.

    ``latency_ms`` has ``p50 p90 p95 p99 max mean`` over successful requests;
    ``server_ms`` has, per reply timing field, ``mean p50 p99``; ``overhead_ms`` is the
    mean client latency minus the mean server ``total_ms`` (network, HTTP, encoding);
    ``schedule_delay_ms`` (rate modes) is send time minus due time.
    """

    start_s: float
    duration_s: float
    count: int
    ok: int
    errors: dict[str, int]
    throughput_fps: float
    latency_ms: dict[str, float | None]
    server_ms: dict[str, dict[str, float | None]] = field(default_factory=dict)
    batch_size_mean: float | None = None
    overhead_ms: float | None = None
    schedule_delay_ms: dict[str, float | None] | None = None
    dropped: int = 0
    stand_in_rate: float | None = None  # share of history slots that were stand-ins

    @property
    def p50_ms(self) -> float | None:
        return self.latency_ms.get("p50")


def percentile(values: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile (0..100), linear interpolation; None for no values."""
    if len(values) == 0:
        return None
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def latency_summary(values_s: Sequence[float], percentiles: Iterable[int] = PERCENTILES) -> dict[str, float | None]:
    """``{"p50", "p90", "p95", "p99", "max", "mean"}`` in milliseconds of latencies in seconds."""
    ms = np.asarray(values_s, dtype=np.float64) * 1e3
    out: dict[str, float | None] = {f"p{q}": percentile(ms, q) for q in percentiles}
    out["max"] = float(ms.max()) if ms.size else None
    out["mean"] = float(ms.mean()) if ms.size else None
    return out


def _stats(values: Sequence[float]) -> dict[str, float | None]:
    arr = np.asarray(values, dtype=np.float64)
    return {"mean": float(arr.mean()) if arr.size else None, "p50": percentile(arr, 50), "p99": percentile(arr, 99)}


def summarize(records: Sequence[RequestRecord], start_s: float, duration_s: float, dropped: int = 0, history_slots: int = 0) -> WindowStats:
    """Statistics of the requests that completed in a window of ``duration_s`` seconds.

    ``history_slots``: history slots per frame (T - 1), for the stand-in rate.
    """
    ok = [r for r in records if r.ok]
    errors = dict(sorted(Counter(r.error for r in records if not r.ok).items()))
    latency = latency_summary([r.latency_s for r in ok])
    replies = [r.server for r in ok if r.server]
    server = {name: _stats([s[name] for s in replies if name in s]) for name in SERVER_FIELDS} if replies else {}
    batch = [s["batch_size"] for s in replies if "batch_size" in s]
    overhead = None
    if replies and latency["mean"] is not None and server["total_ms"]["mean"] is not None:
        overhead = latency["mean"] - server["total_ms"]["mean"]
    delays = [r.sent - r.due for r in records if r.due is not None]
    stand_in_rate = None
    if history_slots > 0 and ok:
        stand_in_rate = sum(r.stand_ins for r in ok) / (history_slots * len(ok))
    return WindowStats(
        start_s=start_s,
        duration_s=duration_s,
        count=len(records),
        ok=len(ok),
        errors=errors,
        throughput_fps=len(ok) / duration_s if duration_s > 0 else 0.0,
        latency_ms=latency,
        server_ms=server,
        batch_size_mean=float(np.mean(batch)) if batch else None,
        overhead_ms=overhead,
        schedule_delay_ms=latency_summary(delays) if delays else None,
        dropped=dropped,
        stand_in_rate=stand_in_rate,
    )


def spread(values: Sequence[float | None]) -> float:
    """``max / min - 1`` of positive values; inf when any is missing or not positive."""
    if not values or any(v is None or not math.isfinite(v) or v <= 0 for v in values):
        return math.inf
    return max(values) / min(values) - 1.0  # type: ignore[type-var, operator]


def is_stable(windows: Sequence[WindowStats], threshold: float = 0.10, n: int = 3) -> bool:
    """perf_analyzer's stability rule on the last ``n`` windows.

    Stable when there are at least ``n`` windows, each with a successful request, and
    both their throughputs and their p50 latencies satisfy ``max / min - 1 <= threshold``.
    """
    if n < 1 or len(windows) < n:
        return False
    last = windows[-n:]
    limit = threshold + 1e-12  # 11 / 10 - 1 is 0.10000000000000009 in floats
    return spread([w.throughput_fps for w in last]) <= limit and spread([w.p50_ms for w in last]) <= limit


# --------------------------------------------------------------------------- soak and open loop

OUTCOMES: tuple[str, ...] = ("ok", "overloaded", "timeout", "other")


def classify(record: RequestRecord, deadline_s: float) -> str:
    """One request's outcome in an open-loop run.

    ``ok``: a 200 within the deadline; ``overloaded``: a 503 that carried Retry-After
    (the service shedding load as it should); ``timeout``: no reply within
    ``deadline_s`` (the client gave up, or the reply came too late to use); ``other``:
    everything else (a 503 without Retry-After, 4xx, 5xx, transport errors).
    """
    if record.ok:
        return "ok" if record.latency_s <= deadline_s else "timeout"
    if record.error is not None and record.error.endswith("Timeout"):
        return "timeout"
    if record.status == 503 and record.retry_after_s is not None:
        return "overloaded"
    return "other"


@dataclass(frozen=True)
class OutcomeCounts:
    """Counts of :func:`classify` outcomes, by status code too, and the p99 of the accepted."""

    sent: int
    ok: int
    overloaded: int
    timeout: int
    other: int
    by_status: dict[str, int]  # "200", "503", "409", ... and exception names for transport errors
    accepted_latency_ms: dict[str, float | None]  # latency_summary of the ok requests

    @property
    def accepted_p99_ms(self) -> float | None:
        return self.accepted_latency_ms.get("p99")


def count_outcomes(records: Sequence[RequestRecord], deadline_s: float) -> OutcomeCounts:
    """Tally an open-loop run's requests (see :func:`classify`)."""
    kinds = Counter(classify(r, deadline_s) for r in records)
    by_status = Counter(str(r.status) if r.status is not None else (r.error or "ok") for r in records)
    accepted = [r.latency_s for r in records if classify(r, deadline_s) == "ok"]
    return OutcomeCounts(
        sent=len(records),
        ok=kinds["ok"],
        overloaded=kinds["overloaded"],
        timeout=kinds["timeout"],
        other=kinds["other"],
        by_status=dict(sorted(by_status.items())),
        accepted_latency_ms=latency_summary(accepted),
    )


def open_loop_schedule(rate_hz: float, duration_s: float, arrival: str, rng: np.random.Generator) -> np.ndarray:
    """Send times (s from the start, ascending, in ``[0, duration_s)``) of an open-loop run.

    ``constant``: every ``1 / rate_hz`` from 0; ``poisson``: exponential gaps of mean
    ``1 / rate_hz``, the first after one gap. The times do not depend on replies.
    """
    if rate_hz <= 0 or duration_s <= 0:
        raise ValueError(f"rate_hz and duration_s must be > 0, got {rate_hz}, {duration_s}")
    if arrival == "constant":
        return np.arange(int(math.ceil(duration_s * rate_hz))) / rate_hz
    if arrival != "poisson":
        raise ValueError(f"arrival must be poisson or constant, got {arrival!r}")
    times: list[np.ndarray] = []
    t = 0.0
    while t < duration_s:  # draw in blocks: the count is not known in advance
        block = t + np.cumsum(rng.exponential(1.0 / rate_hz, max(16, int(rate_hz * duration_s * 0.25))))
        times.append(block)
        t = float(block[-1])
    out = np.concatenate(times)
    return out[out < duration_s]


def linear_slope(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Least-squares slope of ``y`` over ``x``; None with fewer than 2 distinct ``x``."""
    xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if xs.size < 2 or xs.size != ys.size or np.ptp(xs) == 0:
        return None
    xc = xs - xs.mean()
    return float(np.dot(xc, ys - ys.mean()) / np.dot(xc, xc))


@dataclass(frozen=True)
class RssSample:
    """The server's resident memory at one time (s since the level started)."""

    t_s: float
    rss_bytes: int


def rss_slope_mib_per_min(samples: Sequence[RssSample]) -> float | None:
    """Growth of resident memory, MiB per minute, fitted over all samples (least squares)."""
    return linear_slope([s.t_s / 60.0 for s in samples], [s.rss_bytes / 2**20 for s in samples])


def window_series(windows: Sequence[WindowStats]) -> list[dict[str, float | None]]:
    """Per window: start (s), throughput and p50/p99 latency (ms): a soak's timeline."""
    return [{"start_s": w.start_s, "throughput_fps": w.throughput_fps, "p50_ms": w.latency_ms.get("p50"),
             "p99_ms": w.latency_ms.get("p99"), "errors": float(sum(w.errors.values()))} for w in windows]
