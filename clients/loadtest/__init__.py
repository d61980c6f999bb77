"""perf_analyzer-style load tester of a running ResWorld service (``resworld loadtest``).

``runner`` drives sessions (closed loop, fixed frame rate, request rate or open
loop) and measures windows until stable, or for a whole soak; ``stats`` holds the
pure percentile/stability/outcome/slope logic;
``report`` writes the table, JSON and CSV. See ``docs/clients.md``.
"""

from .runner import (
    Budget,
    LevelResult,
    LoadConfig,
    RunResult,
    SceneFrames,
    check_target,
    parse_metrics_rss,
    parse_proc_rss,
    prepare_scenes,
    run,
    run_level,
)
from .stats import (
    OUTCOMES,
    PERCENTILES,
    SERVER_FIELDS,
    OutcomeCounts,
    RequestRecord,
    RssSample,
    WindowStats,
    classify,
    count_outcomes,
    is_stable,
    latency_summary,
    linear_slope,
    open_loop_schedule,
    percentile,
    rss_slope_mib_per_min,
    spread,
    summarize,
    window_series,
)

__all__ = [
    "Budget",
    "LevelResult",
    "OUTCOMES",
    "OutcomeCounts",
    "RssSample",
    "classify",
    "count_outcomes",
    "linear_slope",
    "open_loop_schedule",
    "parse_metrics_rss",
    "parse_proc_rss",
    "rss_slope_mib_per_min",
    "window_series",
    "LoadConfig",
    "PERCENTILES",
    "RequestRecord",
    "RunResult",
    "SERVER_FIELDS",
    "SceneFrames",
    "WindowStats",
    "check_target",
    "is_stable",
    "latency_summary",
    "percentile",
    "prepare_scenes",
    "run",
    "run_level",
    "spread",
    "summarize",
]
