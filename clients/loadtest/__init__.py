"""perf_analyzer-style load tester of a running ResWorld service (``resworld loadtest``).

``runner`` drives sessions (closed loop, fixed frame rate or request rate) and
measures windows until stable; ``stats`` holds the pure percentile/stability logic;
``report`` writes the table, JSON and CSV. See ``docs/clients.md``.
"""

from .runner import Budget, LevelResult, LoadConfig, RunResult, SceneFrames, check_target, prepare_scenes, run, run_level
from .stats import PERCENTILES, SERVER_FIELDS, RequestRecord, WindowStats, is_stable, latency_summary, percentile, spread, summarize

__all__ = [
    "Budget",
    "LevelResult",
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
