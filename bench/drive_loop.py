"""``make bench-drive``: the drive loop's latency against nuPlan's 1 s planner budget.

    resworld bench drive-loop --write-docs          # docs/BENCHMARKS.md (section "drive-loop") + docs/drive-loop.json
    resworld bench drive-loop --json /tmp/dl.json --scenes 2 --episode-s 1.5 --workers 1,2 --no-official   # a quick check

The closed loop of ``resworld drive`` (``resworld_drive.episode.run_episode``: cameras
rendered at the simulated pose every 0.5 s, one served ``model`` call per replanning
step, an episode's session on the service) against a real ``resworld serve``
(``resworld_fleet.process.ServerProcess``, or ``--url``):

1. **tiny** (the shipped export): ``--scenes`` episodes driven with 1, 4 and 16 of
   them at once (``--workers``), each ``--episode-s`` of episode time (two planner
   calls a second). Every call is timed by the episode's clock, as ``resworld drive``
   times it, and split into the client's frame building (PNG encoding), the round
   trip, and the server's own ``timing`` from the reply (request arrival to result,
   with its queue and stage parts); the rendering of the six cameras is timed apart
   (it is a simulator step's work, not the planner call's).
2. **official** on this CPU, fp32 and int8 (the random-init official export of
   ``bench.models``; int8: ``export.quantize.quantize_model``'s default recipe with a
   small calibration set): one episode of ``--official-episode-s`` each, a handful of
   calls, against the same budget (the server's batches of one: there is one episode).

Scenes are built before anything is timed; a short warm-up episode per server is
excluded. The episodes are the ``resworld drive`` seed's scenes ``(seed, i)``; the
same scenes are driven at every concurrency, so the levels differ only in load.

Writes the section ``drive-loop`` of ``docs/BENCHMARKS.md``
(``bench.report.write_owned_section``) and ``docs/drive-loop.json`` with ``--write-docs``
only; otherwise ``--json FILE`` and its Markdown beside it.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import json
import shlex
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

DOCS_MARKDOWN = Path("docs/BENCHMARKS.md")
DOCS_JSON = Path("docs/drive-loop.json")
SECTION = "drive-loop"
SCENE_S = 20.0  # generated scene length at least, seconds (the route must fit)
OFFICIAL_DEADLINE_S = 600.0  # the official servers' request deadline and start-up limit (seconds per frame on a CPU)
Log = Callable[[str], None]


IMAGE_FORMATS = {"raw": "raw pixels", "png": "PNG", "jpeg": "JPEG"}  # resworld drive --image-format


@dataclass(frozen=True)
class DriveLoopConfig:
    """One ``resworld bench drive-loop`` run. Times in seconds, budget in milliseconds.

    Args:
        model_dir: the tiny export served (ignored with ``url``).
        url: a running service to drive instead of starting one.
        workers: the concurrency levels (episodes driven at once).
        scenes: episodes per level (scene ``(seed, i)``), the same at every level.
        episode_s: an episode's length (its ``timeout_s``): two planner calls a second.
        seed: the scenes' seed (1: the held-out seed of ``make drive``).
        budget_ms: per planner call (nuPlan: 1000 ms).
        threads: onnxruntime intra-op threads of the servers started (0: its default).
        official: also drive the official config, fp32 and int8.
        official_episode_s: the official episodes' length (about 6 calls at 3 s).
        cache_dir: the official exports (``bench.models``'s cache, shared with ``resworld bench``).
        warmup_s: the excluded warm-up episode per server (0.5 s: one call).
        image_formats: how the tiny frames carry their images, each driven at every level, the
            formats alternating (``raw``, the drive's default, and ``png``); official: the first.
    """

    model_dir: Path = Path("weights/tiny-export")
    url: str | None = None
    workers: tuple[int, ...] = (1, 4, 16)
    scenes: int = 16
    episode_s: float = 4.0
    seed: int = 1
    budget_ms: float = 1000.0
    threads: int = 0
    official: bool = True
    official_episode_s: float = 3.0
    cache_dir: Path = Path("artifacts/bench")
    warmup_s: float = 0.5
    image_formats: tuple[str, ...] = ("raw", "png")

    def __post_init__(self) -> None:
        problems = []
        bad = [f for f in self.image_formats if f not in IMAGE_FORMATS]
        if bad or not self.image_formats or len(set(self.image_formats)) != len(self.image_formats):
            problems.append(f"image_formats: each of {', '.join(IMAGE_FORMATS)} at most once, got {list(self.image_formats)}")
        if not self.workers or any(w < 1 for w in self.workers):
            problems.append(f"workers must be positive integers, got {list(self.workers)}")
        if self.scenes < 1:
            problems.append(f"scenes must be >= 1, got {self.scenes}")
        for name in ("episode_s", "official_episode_s", "budget_ms", "warmup_s"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if self.seed < 0 or self.threads < 0:
            problems.append("seed and threads must be >= 0")
        if self.url is None and not (Path(self.model_dir) / "manifest.json").is_file():
            problems.append(f"model_dir: no manifest.json in {self.model_dir} (export the shipped model: make ship-export)")
        if problems:
            raise ValueError("; ".join(problems))

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out.update(model_dir=str(self.model_dir), cache_dir=str(self.cache_dir), workers=list(self.workers))
        return out


# --------------------------------------------------------------------------- timing what a step does


class _TimedRenderer:
    """A scene's renderer that appends each ``render`` call's time (s) to ``sink``."""

    def __init__(self, renderer: Any, sink: list[float]):
        self._renderer, self._sink = renderer, sink

    def render(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = self._renderer.render(*args, **kwargs)
        self._sink.append(time.perf_counter() - start)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._renderer, name)


class _TimedScene:
    """A scene whose renderers time their renders (everything else is the scene's own)."""

    def __init__(self, scene: Any, sink: list[float]):
        self._scene, self._sink = scene, sink

    def renderer(self, render: Any) -> _TimedRenderer:
        return _TimedRenderer(self._scene.renderer(render), self._sink)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._scene, name)


@dataclass
class CallRecord:
    """One planner call's parts, seconds (server parts in ms as the reply states them)."""

    encode_s: float
    round_trip_s: float
    server: dict[str, float]  # the reply's ``timing``


def _connection_class():
    from resworld_drive.planners import ServiceConnection

    class TimedConnection(ServiceConnection):
        """``ServiceConnection`` that keeps, per session, each call's round trip and the reply's timing."""

        def __init__(self, target: Any):
            super().__init__(target)
            self.calls: dict[str, list[tuple[float, dict[str, float]]]] = {}
            self._lock = threading.Lock()

        def plan(self, frame: Any) -> Any:
            start = time.perf_counter()
            result = super().plan(frame)
            took = time.perf_counter() - start
            with self._lock:
                self.calls.setdefault(frame.session_id, []).append((took, result.timing.model_dump()))
            return result

    return TimedConnection


def _planner_class():
    from resworld_drive.planners import ServicePlanner

    class TimedPlanner(ServicePlanner):
        """The served ``model`` method, timing how long its frame takes to build (the images' encoding)."""

        def __init__(self, connection: Any):
            super().__init__("model", connection)
            self.encode_s: list[float] = []

        def frame(self, inp: Any) -> Any:
            start = time.perf_counter()
            out = super().frame(inp)
            self.encode_s.append(time.perf_counter() - start)
            return out

    return TimedPlanner


def _pct(values: Sequence[float], q: float, scale: float = 1.0) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q) * scale) if len(values) else None


def _stats_ms(values_s: Sequence[float]) -> dict[str, float | None]:
    """p50, p99, mean and max in milliseconds of values in seconds."""
    v = np.asarray(values_s, dtype=np.float64) * 1e3
    if not v.size:
        return {"p50": None, "p99": None, "mean": None, "max": None}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "mean": float(v.mean()), "max": float(v.max())}


def drive_level(worlds: Sequence[Any], connection: Any, workers: int, render: Any, budget_s: float,
                episode_s: float, log: Log = print, label: str = "") -> dict[str, Any]:
    """Drive every world once with ``workers`` episodes at once; every call's and render's time."""
    from resworld_drive.episode import EpisodeConfig, run_episode
    from resworld_drive.planners import session_id_for

    Planner = _planner_class()
    config = EpisodeConfig(render=render, budget_s=budget_s)

    def one(world: Any) -> dict[str, Any]:
        renders: list[float] = []
        real_scene = world.scene
        world.scene = _TimedScene(real_scene, renders)  # this episode's world only; put back below
        planner = Planner(connection)
        try:
            result = run_episode(world, planner, config)
        finally:
            world.scene = real_scene
        calls = connection.calls.pop(session_id_for(world.episode_id, "model"), [])
        assert len(calls) == len(result.latencies_s) == len(planner.encode_s), \
            f"{world.episode_id}: {len(calls)} replies for {len(result.latencies_s)} calls"
        return {"latency_s": list(result.latencies_s), "render_s": renders[:len(result.latencies_s)],
                "calls": [CallRecord(e, rt, timing) for e, (rt, timing) in zip(planner.encode_s, calls)],
                "end_reason": result.end_reason}

    started = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        episodes = list(pool.map(one, worlds))
    wall = time.perf_counter() - started
    latency = [x for e in episodes for x in e["latency_s"]]
    render_s = [x for e in episodes for x in e["render_s"]]
    calls = [c for e in episodes for c in e["calls"]]
    server = [c.server["total_ms"] / 1e3 for c in calls]
    round_trip = [c.round_trip_s for c in calls]
    steps = [r + lat for e in episodes for r, lat in zip(e["render_s"], e["latency_s"])]
    row = {
        "label": label,
        "workers": workers,
        "episodes": len(episodes),
        "episode_s": episode_s,
        "planner_calls": len(latency),
        "budget_ms": budget_s * 1e3,
        "budget_misses": int(sum(x > budget_s for x in latency)),
        "call_ms": _stats_ms(latency),
        "round_trip_ms": _stats_ms(round_trip),
        "server_ms": _stats_ms(server),
        # what the client adds to the server's time: frame building (PNG), HTTP, reply parsing
        "client_ms": _stats_ms([lat - s for lat, s in zip(latency, server)]),
        "encode_ms": _stats_ms([c.encode_s for c in calls]),
        "transport_ms": _stats_ms([rt - s for rt, s in zip(round_trip, server)]),
        "server_parts_p50_ms": {k: _pct([c.server[k] for c in calls], 50)
                                for k in ("decode_ms", "queue_ms", "image_ms", "bev_ms", "head_ms")},
        "mean_batch_size": float(np.mean([c.server["batch_size"] for c in calls])) if calls else None,
        "render_ms": _stats_ms(render_s),
        "step_ms": _stats_ms(steps),  # render + planner call: a replanning step's own work
        "wall_s": wall,
        "calls_per_s": len(latency) / wall if wall > 0 else None,
        "end_reasons": {r: sum(e["end_reason"] == r for e in episodes) for r in sorted({e["end_reason"] for e in episodes})},
    }
    c = row["call_ms"]
    log(f"drive-loop: {label} x{workers}: {row['planner_calls']} calls in {wall:.0f} s, p50 {c['p50']:.0f} ms, "
        f"p99 {c['p99']:.0f} ms, {row['budget_misses']} over {budget_s * 1e3:g} ms")
    return row


def build_worlds(seed: int, count: int, longest_s: float, log: Log = print) -> list[Any]:
    """The episodes' worlds (scene ``(seed, i)``), built before anything is timed, for episodes up to ``longest_s``.

    The scenes are generated ``SCENE_S`` long at least: a scene of a second or two may
    end before the route it must hold (150 m at least). ``_with_timeout`` cuts an episode.
    """
    from resworld_drive.world import EpisodeSpec, EpisodeWorld

    start = time.perf_counter()
    worlds = [EpisodeWorld.build(EpisodeSpec(seed=(seed, i), timeout_s=max(SCENE_S, longest_s))) for i in range(count)]
    log(f"drive-loop: built {count} scenes in {time.perf_counter() - start:.0f} s")
    return worlds


def _with_timeout(world: Any, timeout_s: float) -> Any:
    """The same world with another episode length (the scene is reused, not regenerated)."""
    from dataclasses import replace

    from resworld_drive.world import EpisodeWorld

    assert timeout_s <= world.spec.timeout_s, f"an episode of {timeout_s} s in a scene built for {world.spec.timeout_s} s"
    return EpisodeWorld(world.scene, replace(world.spec, timeout_s=timeout_s), world.vehicle)


def drive_server(url: str, worlds: Sequence[Any], levels: Sequence[int], cfg: DriveLoopConfig, episode_s: float,
                 label: str, log: Log, image_formats: Sequence[str] = ("raw",)) -> dict[str, Any]:
    """Every level against one service, once per image format: a warm-up episode per format first (excluded),
    then the levels in order, the formats alternating within each level (side by side)."""
    from resworld_data.world import RenderConfig
    from resworld_drive.planners import ServiceTarget

    Connection = _connection_class()
    with contextlib.ExitStack() as stack:
        # no re-sends: a call's time is one request's, and a failed request fails the run
        connections = {f: stack.enter_context(Connection(ServiceTarget(url=url, timeout_s=OFFICIAL_DEADLINE_S, retries=0,
                                                                        image_format=f)))
                       for f in image_formats}
        info = connections[image_formats[0]].model_info
        render = RenderConfig(height=info.image_height, width=info.image_width)
        for f, connection in connections.items():
            drive_level([_with_timeout(worlds[0], min(cfg.warmup_s, episode_s))], connection, 1, render, cfg.budget_ms / 1e3,
                        cfg.warmup_s, log=lambda line: None, label="warm-up")
        rows = []
        for k, w in enumerate(levels):
            for f in (image_formats if k % 2 == 0 else image_formats[::-1]):
                row = drive_level(worlds, connections[f], w, render, cfg.budget_ms / 1e3, episode_s, log, f"{label} {f}")
                rows.append({**row, "image_format": f})
        rows.sort(key=lambda r: (list(image_formats).index(r["image_format"]), list(levels).index(r["workers"])))
        model = {"name": info.name, "version": info.version, "hash": info.hash, "trained": info.trained,
                 "image": f"{info.image_width}x{info.image_height}"}
    return {"model": model, "levels": rows}


def _official_exports(cfg: DriveLoopConfig, log: Log) -> dict[str, Path]:
    """The random-init official export (``bench.models``' cache) and its int8 copy (cached beside it)."""
    from bench.models import prepare_model
    from export.quantize import QuantizeOptions, quantize_model
    from model.config import get_config
    from resworld_runtime.manifest import Manifest, ManifestError

    fp32 = prepare_model(get_config("official"), cfg.cache_dir, "official", 0, None, log)
    int8_dir = Path(cfg.cache_dir) / "official-int8-drive"
    try:
        fresh = Manifest.load(int8_dir, verify=True).quantization.get("source_model_hash") == fp32.manifest.model_hash
    except (ManifestError, OSError, AttributeError):
        fresh = False
    if not fresh:
        # the default recipe (image + bev convolutions, QDQ) on a small calibration set: what the drive
        # loop measures is the speed; what int8 costs in accuracy is bench/precision.py's subject
        log(f"drive-loop: quantising the official export to {int8_dir} (2 calibration samples)")
        quantize_model(fp32.model_dir, int8_dir, QuantizeOptions(calibration_samples=2, held_out_samples=1, scenes=2,
                                                                  frames_per_scene=4, threads=cfg.threads), log=log)
    return {"fp32": fp32.model_dir, "int8": int8_dir}


def run(cfg: DriveLoopConfig, log: Log = print) -> dict[str, Any]:
    """The whole run (module docstring); the JSON-ready result."""
    from bench.machine import cpu_seconds, default_threads, describe, foreign_cpu_share, load_average
    from bench.server import ServerProcess

    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    cpu0 = cpu_seconds()
    settings = {"RESWORLD_INTRA_OP_THREADS": str(cfg.threads)}
    doc: dict[str, Any] = {"generated_at": started, "config": cfg.to_json(),
                           "machine": describe(cfg.threads or default_threads())}
    scenes = build_worlds(cfg.seed, cfg.scenes, max(cfg.episode_s, cfg.official_episode_s), log)
    worlds = [_with_timeout(w, cfg.episode_s) for w in scenes]
    if cfg.url is not None:
        doc["tiny"] = {"server": cfg.url, **drive_server(cfg.url, worlds, cfg.workers, cfg, cfg.episode_s, "tiny", log,
                                                         cfg.image_formats)}
    else:
        with ServerProcess(cfg.model_dir, settings) as server:
            doc["tiny"] = {"server": f"resworld serve --model-dir {cfg.model_dir}",
                           **drive_server(server.url, worlds, cfg.workers, cfg, cfg.episode_s, "tiny", log, cfg.image_formats)}
    doc["official"] = []
    if cfg.official:
        official_worlds = [_with_timeout(scenes[0], cfg.official_episode_s)]
        for precision, model_dir in _official_exports(cfg, log).items():
            # one episode: batches of one, so the server's warm-up runs no official batch of 8 on the CPU; a call
            # over the budget is counted, never cut, so the server's own deadline must not cut it either
            official_settings = {**settings, "RESWORLD_MAX_BATCH_SIZE": "1", "RESWORLD_REQUEST_TIMEOUT_S": str(OFFICIAL_DEADLINE_S)}
            with ServerProcess(model_dir, official_settings, ready_timeout_s=OFFICIAL_DEADLINE_S) as server:
                part = drive_server(server.url, official_worlds, (1,), cfg, cfg.official_episode_s, f"official {precision}", log,
                                    cfg.image_formats[:1])
            doc["official"].append({"precision": precision, "model_dir": str(model_dir), **part})
    wall = time.perf_counter() - t0
    doc["duration_s"] = wall
    doc["machine"]["load_average_at_end"] = load_average()
    doc["machine"]["foreign_cpu_share"] = foreign_cpu_share(cpu0, cpu_seconds(), wall, doc["machine"]["logical_cpus"] or 1)
    return doc


# --------------------------------------------------------------------------- the report


def _f(x: float | None, spec: str = ".0f") -> str:
    return "-" if x is None else format(x, spec)


def _row(model: str, r: dict[str, Any]) -> str:
    c, s, cl, rd, st = r["call_ms"], r["server_ms"], r["client_ms"], r["render_ms"], r["step_ms"]
    within = "yes" if c["p99"] is not None and c["p99"] <= r["budget_ms"] else "**no**"
    frames = IMAGE_FORMATS[r.get("image_format", "png")]
    return (f"| {model} | {frames} | {r['workers']} | {r['planner_calls']} | {_f(c['p50'])} | {_f(c['p99'])} | "
            f"{r['budget_misses']}/{r['planner_calls']} | {within} | {_f(s['p50'])} | {_f(s['p99'])} | "
            f"{_f(r['server_parts_p50_ms']['queue_ms'])} | {_f(cl['p50'])} | {_f(r['encode_ms']['p50'])} | "
            f"{_f(rd['p50'])} | {_f(st['p50'])} / {_f(st['p99'])} | {_f(r['mean_batch_size'], '.1f')} | "
            f"{_f(r['calls_per_s'], '.2f')} |")


def markdown(doc: dict[str, Any], command: str) -> str:
    """The section of docs/BENCHMARKS.md (no markers: ``write_owned_section`` adds them)."""
    cfg, m = doc["config"], doc["machine"]
    load = m.get("load_average_at_start")
    foreign = m.get("foreign_cpu_share")
    lines = [
        "## Drive loop: planner calls against the 1 s budget",
        "",
        f"Generated by `{command}` on {doc['generated_at']} in {doc['duration_s']:.0f} s; the numbers are also in "
        f"`{doc.get('json_path', DOCS_JSON)}`. Machine: {m.get('cpu_model')}, {m.get('usable_cpus')} usable CPUs "
        f"({m.get('physical_cores')} physical cores), server threads {cfg['threads']} (0: onnxruntime's default), "
        f"load average at start {load}"
        + (f", {100 * foreign:.0f} % of the CPU time used by other processes during the run" if foreign is not None else "")
        + ".",
        "",
        f"`resworld drive`'s closed loop (`model` method, one service session per episode) against "
        f"`resworld serve`, its frames carrying {_formats_text(cfg.get('image_formats') or ['png'])} (`--image-format`; "
        "each format at every level, the formats alternating): "
        f"{cfg['scenes']} episode{'s' if cfg['scenes'] > 1 else ''} of {cfg['episode_s']:g} s (scenes "
        f"`({cfg['seed']}, i)`, a call every 0.5 s) per level, driven {_levels_text(cfg['workers'])} at once "
        f"(`--workers`); official: one episode of "
        f"{cfg['official_episode_s']:g} s per precision (random-init weights: speed only). A call is timed as "
        f"`resworld drive` times it (nuPlan's budget: {cfg['budget_ms']:g} ms per call, overruns counted, never cut). "
        "*server* is the reply's `timing.total_ms` (request arrival to result; *queue* its wait for the engine); "
        "*client* is the call minus the server: building the frame (*encode*: six cameras' PNG, or their raw bytes) "
        "plus HTTP and parsing. *render* (the six cameras at the simulated pose) is not part of the call but of the simulator "
        "step; *step* is render + call.",
        "",
        "| model | frames | episodes at once | calls | call p50 ms | call p99 ms | over budget | p99 within | server p50 ms | "
        "server p99 ms | queue p50 ms | client p50 ms | encode p50 ms | render p50 ms | step p50 / p99 ms | mean batch | calls/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    tiny = doc["tiny"]
    for r in tiny["levels"]:
        lines.append(_row(f"tiny ({tiny['model']['image']})", r))
    for part in doc["official"]:
        for r in part["levels"]:
            lines.append(_row(f"official {part['precision']} ({part['model']['image']})", r))
    lines += ["", _verdict(doc), ""]
    return "\n".join(lines)


def _one_of(names: Sequence[str]) -> str:
    """``a``, ``a or b``, ``a, b or c``."""
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def _formats_text(formats: Sequence[str]) -> str:
    """raw pixels or PNG."""
    return _one_of([IMAGE_FORMATS[f] for f in formats])


def _levels_text(levels: Sequence[int]) -> str:
    """1, 4 or 16."""
    return _one_of([str(w) for w in levels])


def _verdict(doc: dict[str, Any]) -> str:
    """One paragraph: where the budget holds, and what the time goes to where it does not."""
    out = []
    for r in doc["tiny"]["levels"]:
        c = r["call_ms"]
        share = None if not c["p50"] else r["server_parts_p50_ms"]["queue_ms"] / c["p50"]
        state = "holds" if c["p99"] <= r["budget_ms"] else "is missed"
        out.append(f"tiny, {IMAGE_FORMATS[r.get('image_format', 'png')]}, at {r['workers']} at once: the budget {state} "
                   f"at p99 ({c['p99']:.0f} ms, "
                   f"{r['budget_misses']} of {r['planner_calls']} calls over)"
                   + (f"; {100 * share:.0f} % of the median call is the server's queue" if share is not None else ""))
    for part in doc["official"]:
        for r in part["levels"]:
            c = r["call_ms"]
            out.append(f"official {part['precision']} on this CPU: p50 {c['p50']:.0f} ms, p99 {c['p99']:.0f} ms, "
                       f"{r['budget_misses']} of {r['planner_calls']} calls over {r['budget_ms']:g} ms")
    return "Reading: " + "; ".join(out) + "."


# --------------------------------------------------------------------------- the command


def _levels(text: str) -> tuple[int, ...]:
    try:
        levels = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--workers: expected comma-separated integers, got {text!r}") from None
    if not levels or any(w < 1 for w in levels):
        raise argparse.ArgumentTypeError(f"--workers: each level must be >= 1, got {text!r}")
    return levels


def _formats(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``resworld bench drive-loop``."""
    d = DriveLoopConfig.__dataclass_fields__
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--model-dir", type=Path, default=d["model_dir"].default, help="tiny export to serve (default %(default)s)")
    where.add_argument("--url", default=None, help="drive a running service instead of starting one")
    parser.add_argument("--workers", type=_levels, default=d["workers"].default, help="concurrency levels (default 1,4,16)")
    parser.add_argument("--scenes", type=int, default=d["scenes"].default, help="episodes per level (default %(default)s)")
    parser.add_argument("--episode-s", type=float, default=d["episode_s"].default, help="episode length, s (default %(default)s)")
    parser.add_argument("--seed", type=int, default=d["seed"].default, help="scene seed (default %(default)s)")
    parser.add_argument("--budget-ms", type=float, default=d["budget_ms"].default, help="per call (default %(default)s)")
    parser.add_argument("--threads", type=int, default=d["threads"].default, help="server onnxruntime threads (0: default)")
    parser.add_argument("--image-formats", type=_formats, default=d["image_formats"].default,
                        help=f"tiny frames' image formats, side by side (default {','.join(d['image_formats'].default)}; "
                        f"of {','.join(IMAGE_FORMATS)}); official: the first")
    parser.add_argument("--no-official", dest="official", action="store_false", help="tiny only")
    parser.add_argument("--official-episode-s", type=float, default=d["official_episode_s"].default,
                        help="official episode length, s (default %(default)s: about 6 calls)")
    parser.add_argument("--cache-dir", type=Path, default=d["cache_dir"].default, help="official exports (default %(default)s)")
    parser.add_argument("--json", type=Path, default=None, help="write the run here (and its Markdown beside it)")
    parser.add_argument("--write-docs", action="store_true",
                        help=f"write {DOCS_JSON} and the section {SECTION!r} of {DOCS_MARKDOWN}")


def command_line(args: argparse.Namespace) -> str:
    parts = ["resworld", "bench", "drive-loop"]
    d = DriveLoopConfig()
    if args.url is not None:
        parts += ["--url", args.url]
    elif Path(args.model_dir) != d.model_dir:
        parts += ["--model-dir", str(args.model_dir)]
    if tuple(args.workers) != d.workers:
        parts += ["--workers", ",".join(map(str, args.workers))]
    if tuple(args.image_formats) != d.image_formats:
        parts += ["--image-formats", ",".join(args.image_formats)]
    for flag, name in (("--scenes", "scenes"), ("--episode-s", "episode_s"), ("--seed", "seed"), ("--budget-ms", "budget_ms"),
                       ("--threads", "threads"), ("--official-episode-s", "official_episode_s")):
        if getattr(args, name) != getattr(d, name):
            parts += [flag, f"{getattr(args, name):g}"]
    if not args.official:
        parts.append("--no-official")
    if Path(args.cache_dir) != d.cache_dir:
        parts += ["--cache-dir", str(args.cache_dir)]
    if args.write_docs:
        parts.append("--write-docs")
    if args.json is not None:
        parts += ["--json", str(args.json)]
    return shlex.join(parts)


def run_command(args: argparse.Namespace) -> int:
    """``resworld bench drive-loop``: run, then write the JSON and the Markdown section."""
    say = lambda line: print(f"resworld bench drive-loop: error: {line}", file=sys.stderr)  # noqa: E731
    if args.write_docs == (args.json is not None):
        say("give --json FILE, or --write-docs for docs/ (one of them)")
        return 2
    if args.json is not None and Path(args.json).resolve().parent == DOCS_JSON.parent.resolve():
        say(f"--json {args.json}: docs/ is written with --write-docs only")
        return 2
    try:
        cfg = DriveLoopConfig(model_dir=Path(args.model_dir), url=args.url, workers=tuple(args.workers), scenes=args.scenes,
                              episode_s=args.episode_s, seed=args.seed, budget_ms=args.budget_ms, threads=args.threads,
                              official=args.official, official_episode_s=args.official_episode_s, cache_dir=Path(args.cache_dir),
                              image_formats=tuple(args.image_formats))
    except ValueError as exc:
        say(str(exc))
        return 2
    command = command_line(args)
    doc = run(cfg, log=lambda line: print(line, file=sys.stderr, flush=True))
    json_path = DOCS_JSON if args.write_docs else Path(args.json)
    doc.update(command=command, json_path=str(json_path))
    text = markdown(doc, command)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    if args.write_docs:
        from bench.report import write_owned_section

        write_owned_section(DOCS_MARKDOWN, SECTION, text)
        print(f"wrote {DOCS_JSON} and the {SECTION!r} section of {DOCS_MARKDOWN}", file=sys.stderr)
    else:
        json_path.with_suffix(".md").write_text(text)
        print(f"wrote {json_path} and {json_path.with_suffix('.md')}", file=sys.stderr)
    print(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="resworld bench drive-loop", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_command(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
