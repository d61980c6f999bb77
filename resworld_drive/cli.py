"""``resworld drive``: the served planner and its baselines in closed loop, scored like NAVSIM and Bench2Drive.

    resworld drive --model-dir weights/tiny-export --scenes 4 --seed 1 --json drive.json --markdown drive.md
    resworld drive --url http://127.0.0.1:8000 --scenes 4 --seed 1 --methods model,prior --json drive.json
    resworld drive --model-dir weights/tiny-export --scenes 1 --seed 1 --json drive.json --watch 8765 --record runs/

Episode ``i`` of a run is the synthetic scene seeded ``(seed, i)`` (the training data is
seed 0: ``docs/training.md``), its route cut from the logged ego's drive. Every method
drives every episode closed loop (``episode.run_episode``: 10 Hz, a new plan every
0.5 s, cameras rendered at the simulated pose) and is scored with Bench2Drive's driving
score; from the logged ego's states along the same episode (every ``--pdm-every``-th
NAVSIM start state) each method's one plan is simulated for its horizon and scored
with NAVSIM's PDM score. ``docs/driving.md`` gives the definitions and what differs.

The same seed gives the same JSON numbers (latency and budget misses aside), with any
``--workers``, served or in process: episodes run in threads but are reported in
order, and the in-process service plans one frame per batch.

``--watch [HOST:]PORT`` shows each episode live in the viewer page with the scene
around it (``watch.py``; one URL printed per episode as it starts); ``--record DIR``
writes each episode and method to MCAP (``recording.py``). Neither changes a score.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from clients.sdk import IMAGE_FORMATS
from resworld_data.world import RenderConfig, WorldConfig
from resworld_data.world.config import WORLD_PRESETS

from . import scoring
from .episode import EpisodeConfig, run_episode, run_pdm
from .planners import (
    METHODS,
    SERVICE_METHODS,
    DriveServiceError,
    PlannerFactory,
    ServiceConnection,
    ServiceTarget,
    in_process_settings,
    parse_methods,
    session_id_for,
)
from .recording import EpisodeRecording, RecordingConnection, ReplyLog, record_target
from .report import EpisodeRecord, episode_rows, markdown_table, plot_episode, plot_summary, summary_rows, write_csv
from .watch import (
    DriveTaps,
    SceneEntry,
    SceneHub,
    WatchAddress,
    WatchServer,
    add_scene_routes,
    scene_app,
    viewer_url,
)
from .world import MODES, EpisodeSpec, EpisodeWorld

# Baselines read no pixels: their cameras are rendered at a token size (the episode
# loop renders for every planner), which keeps a baseline episode cheap.
BASELINE_RENDER = RenderConfig(height=8, width=16)


@dataclass(frozen=True)
class DriveConfig:
    """One ``resworld drive`` run.

    Args:
        scenes: episodes, one per scene seeded ``(seed, i)``.
        seed: the run's seed (0 is the shipped model's training data).
        methods: planners to drive (``planners.METHODS``), in table order.
        agents: ``non-reactive`` (logged agents) or ``reactive`` (IDM agents see the
            ego) in the closed loop; PDM starts are non-reactive, as NAVSIM's.
        budget_ms: per planner call (nuPlan: 1000 ms); calls over it are counted.
        workers: episodes driven at once (threads; the service does the heavy work).
        pdm_every: score every k-th NAVSIM start state of an episode (0: no PDM score).
        timeout_s: an episode's time limit (episode time, seconds).
        route_length_m: an episode's route length.
        world: the synthetic world's configuration (the training data's by default).
    """

    scenes: int
    seed: int
    methods: tuple[str, ...] = METHODS
    agents: str = "non-reactive"
    budget_ms: float = 1000.0
    workers: int = 1
    pdm_every: int = 1
    timeout_s: float = 60.0
    route_length_m: float = 175.0
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self) -> None:
        if self.scenes < 1:
            raise ValueError(f"scenes must be >= 1, got {self.scenes}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        parse_methods(",".join(self.methods))
        if self.agents not in MODES:
            raise ValueError(f"agents must be one of {', '.join(MODES)}, got {self.agents!r}")
        if not self.budget_ms > 0:
            raise ValueError(f"budget_ms must be > 0, got {self.budget_ms}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.pdm_every < 0:
            raise ValueError(f"pdm_every must be >= 0 (0: no PDM score), got {self.pdm_every}")

    @property
    def needs_service(self) -> bool:
        return any(m in SERVICE_METHODS for m in self.methods)

    def specs(self) -> list[EpisodeSpec]:
        """The run's episodes: scene ``(seed, i)``, its route from the logged ego at tick 0."""
        return [EpisodeSpec(seed=(self.seed, i), route_length_m=self.route_length_m, timeout_s=self.timeout_s,
                            world=self.world) for i in range(self.scenes)]

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["methods"] = list(self.methods)
        out["world"] = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.world).items()}
        return out


# --------------------------------------------------------------------------- one episode


def drive_episode(index: int, spec: EpisodeSpec, config: DriveConfig, factory: PlannerFactory,
                  render: RenderConfig, clock: Callable[[], float] = time.perf_counter,
                  observe: DriveTaps | None = None) -> tuple[list[EpisodeRecord], dict[str, bool]]:
    """Every method of ``config`` through one episode (in method order), scored; and
    what kind of episode it is (its route turns, the logged ego stops on it).

    ``observe`` gives each closed-loop episode its observer (the page's scenes, the recording).
    """
    world = EpisodeWorld.build(spec)
    kind = {"turn": world.has_turn(), "stop": world.has_stop()}
    records = []
    for method in config.methods:
        episode_config = EpisodeConfig(mode=config.agents, render=render if method in SERVICE_METHODS else BASELINE_RENDER,
                                       budget_s=config.budget_ms / 1e3)
        observer = None if observe is None else observe(world.episode_id, method)
        try:
            result = run_episode(world, factory.make(method), episode_config, clock, observer)
        finally:
            if observer is not None:
                observer.close()
        closed = scoring.score_closed_loop(result.ego, result.agents, result.map, result.signals, result.route_length_m)
        cases = run_pdm(world, factory.make(method), episode_config, clock, every=config.pdm_every) if config.pdm_every else []
        records.append(EpisodeRecord(index, method, result, closed, tuple(c.result for c in cases),
                                     tuple(c.latency_s for c in cases)))
    return records, kind


# --------------------------------------------------------------------------- a run


@dataclass(frozen=True, eq=False)
class DriveRun:
    """A finished run: its records (episode order, then method order) and the JSON summary."""

    config: DriveConfig
    records: tuple[EpisodeRecord, ...]
    summary: dict[str, Any]


def run_drive(config: DriveConfig, target: ServiceTarget | None = None, ego_mlp_path: Path | None = None,
              progress: Callable[[str], None] | None = None, clock: Callable[[], float] = time.perf_counter,
              connect: Callable[[ServiceTarget], ServiceConnection] = ServiceConnection,
              observe: DriveTaps | None = None) -> DriveRun:
    """Drive every episode with every method; ``target`` is needed for the served methods.

    ``progress`` gets a line per finished episode; ``clock`` times the planner calls;
    ``connect`` makes the service connection (tests wrap it to act mid-episode);
    ``observe`` watches and records the closed-loop episodes (``--watch``, ``--record``).
    """
    if config.needs_service and target is None:
        served = ", ".join(m for m in config.methods if m in SERVICE_METHODS)
        raise ValueError(f"methods {served} need the service: give --url or --model-dir")
    specs = config.specs()
    say = progress or (lambda line: None)
    connection = connect(target) if (target is not None and config.needs_service) else None
    started = clock()
    with connection if connection is not None else contextlib.nullcontext():
        info = connection.model_info if connection is not None else None
        render = RenderConfig(height=info.image_height, width=info.image_width) if info else BASELINE_RENDER
        factory = PlannerFactory(connection=connection, ego_mlp_path=ego_mlp_path)
        factory.prepare(config.methods)  # a missing weights file fails now, not in the first episode
        results: dict[int, list[EpisodeRecord]] = {}
        kinds: dict[int, dict[str, bool]] = {}
        with concurrent.futures.ThreadPoolExecutor(max_workers=config.workers) as pool:
            futures = {pool.submit(drive_episode, i, spec, config, factory, render, clock, observe): i
                       for i, spec in enumerate(specs)}
            for future in concurrent.futures.as_completed(futures):
                i = futures[future]
                results[i], kinds[i] = future.result()
                line = ", ".join(f"{r.method} DS {r.closed.driving_score:.2f} RC {r.closed.route_completion:.2f}"
                                 + (f" PDMS {np.mean([p.pdms for p in r.pdm]):.2f}" if r.pdm else "")
                                 for r in results[i])
                say(f"drive: episode {len(results)}/{len(specs)} ({specs[i].episode_id}) "
                    f"{clock() - started:.0f} s: {line}")
    records = tuple(r for i in range(len(specs)) for r in results[i])
    summary = {
        "episodes": len(specs),
        "seed": config.seed,
        "config": config.to_json(),
        "service": None if connection is None else {
            "where": "url" if target.url is not None else "in_process",
            "model": info.name, "version": info.version, "hash": info.hash, "trained": info.trained,
        },
        "episode_ids": [s.episode_id for s in specs],
        # NAVSIM's navtest drops trivially straight scenes; here they stay, and are counted
        "episode_kinds": {
            "turn": sum(k["turn"] for k in kinds.values()),
            "stop": sum(k["stop"] for k in kinds.values()),
            "trivial": sum(not (k["turn"] or k["stop"]) for k in kinds.values()),
        },
        "rows": summary_rows(records, config.methods),
    }
    return DriveRun(config, records, summary)


def write_outputs(run: DriveRun, json_path: Path, markdown_path: Path | None = None, out_dir: Path | None = None) -> None:
    """The JSON summary; the Markdown table; per-episode CSV, BEV figures and the summary figure under ``out_dir``."""
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(run.summary, indent=2, allow_nan=False) + "\n")
    if markdown_path is not None:
        markdown_path.parent.mkdir(parents=True, exist_ok=True)
        c = run.config
        head = (f"`resworld drive`: {c.scenes} episodes, seed {c.seed}, {c.agents} agents, "
                f"PDM every {c.pdm_every} start(s), budget {c.budget_ms:g} ms\n\n")
        markdown_path.write_text(head + markdown_table(run.summary["rows"]))
    if out_dir is not None:
        write_csv(out_dir / "episodes.csv", episode_rows(run.records))
        for episode_id in run.summary["episode_ids"]:
            plot_episode(out_dir / "bev" / f"{episode_id}.png", [r for r in run.records if r.episode_id == episode_id])
        plot_summary(out_dir / "summary.png", run.summary["rows"])


# --------------------------------------------------------------------------- the command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", help="a running service or fleet router, http://host:port")
    where.add_argument("--model-dir", type=Path, help="an exported model, served in this process")
    parser.add_argument("--scenes", type=int, required=True, help="episodes (one synthetic scene each)")
    parser.add_argument("--seed", type=int, required=True, help="scene i is seeded (seed, i); 0 is the training data")
    parser.add_argument("--world", choices=sorted(WORLD_PRESETS), default="default",
                        help="the synthetic world: default, or dynamic (crossing pedestrians, pull-outs, cut-ins, braking leaders)")
    parser.add_argument("--agents", choices=MODES, default="non-reactive", help="closed-loop agents (default non-reactive)")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)} (default all)")
    parser.add_argument("--budget-ms", type=float, default=1000.0, help="planner time per call (nuPlan: 1000 ms)")
    parser.add_argument("--workers", type=int, default=1, help="episodes driven at once (default 1)")
    parser.add_argument("--pdm-every", type=int, default=1, help="score every k-th PDM start state (0: none; default 1)")
    parser.add_argument("--timeout-s", type=float, default=60.0, help="episode time limit, seconds (default 60)")
    parser.add_argument("--route-length-m", type=float, default=175.0, help="route length, metres (150 ... 200)")
    parser.add_argument("--ego-mlp", type=Path, help="ego-MLP weights (default weights/ego_mlp.npz)")
    parser.add_argument("--api-key", help="the service's API key (--url)")
    parser.add_argument("--image-format", choices=IMAGE_FORMATS, default=ServiceTarget.image_format,
                        help="frame images: raw pixels (default: nothing to encode or decode), png (lossless, smaller) or jpeg")
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime threads of the in-process service (0: default)")
    parser.add_argument("--json", type=Path, required=True, help="write the per-method summary here")
    parser.add_argument("--markdown", type=Path, help="write the Markdown table here")
    parser.add_argument("--out", type=Path, help="per-episode CSV, BEV figures and a summary figure here")
    parser.add_argument("--watch", metavar="[HOST:]PORT",
                        help="show each episode live in the viewer page with its scene (served here on PORT, "
                             "loopback unless HOST is given; 0: any free port); one URL printed per episode")
    parser.add_argument("--watch-speed", type=float, default=1.0, metavar="X",
                        help="while a page watches an episode, run it at X times wall-clock speed (default 1: as it "
                             "would happen; 0: as fast as it computes)")
    parser.add_argument("--record", type=Path, metavar="DIR",
                        help="write each episode and method to DIR/<episode id>.<method>.mcap (Foxglove schemas)")


def run(args: argparse.Namespace) -> int:
    try:
        config = DriveConfig(scenes=args.scenes, seed=args.seed, methods=parse_methods(args.methods), agents=args.agents,
                             budget_ms=args.budget_ms, workers=args.workers, pdm_every=args.pdm_every,
                             timeout_s=args.timeout_s, route_length_m=args.route_length_m, world=WORLD_PRESETS[args.world]())
        target = None
        if args.url is not None or args.model_dir is not None:
            target = ServiceTarget(url=args.url, model_dir=args.model_dir, api_key=args.api_key,
                                   image_format=args.image_format, intra_op_threads=args.threads)
        if config.needs_service and target is None:
            raise ValueError("the methods model, prior and model_no_ego need the service: give --url or --model-dir")
        watch = None if args.watch is None else WatchAddress.parse(args.watch)
        if not (args.watch_speed >= 0 and math.isfinite(args.watch_speed)):
            raise ValueError(f"--watch-speed {args.watch_speed}: must be a finite number >= 0")
        if args.record is not None and args.record.exists() and not args.record.is_dir():
            raise ValueError(f"--record {args.record}: not a directory")
    except ValueError as exc:
        print(f"resworld drive: {exc}", file=sys.stderr)
        return 2
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    try:
        with contextlib.ExitStack() as stack:
            taps, connect = observers(config, target, watch, args.record, stack, say, args.watch_speed)
            result = run_drive(config, target, args.ego_mlp, progress=say, connect=connect, observe=taps)
    except FileNotFoundError as exc:  # ego-MLP weights
        print(f"resworld drive: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the --watch address is taken, --record cannot be written
        print(f"resworld drive: {exc}", file=sys.stderr)
        return 2
    except DriveServiceError as exc:  # the service refused or lost a frame beyond the retries
        print(f"resworld drive: {exc}", file=sys.stderr)
        return 1
    write_outputs(result, args.json, args.markdown, args.out)
    print(markdown_table(result.summary["rows"]), end="")
    return 0


def observers(config: DriveConfig, target: ServiceTarget | None, watch: WatchAddress | None, record_dir: Path | None,
              stack: contextlib.ExitStack, say: Callable[[str], None] = print, watch_speed: float = 0.0,
              ) -> tuple[DriveTaps | None, Callable[[ServiceTarget], ServiceConnection]]:
    """The run's observers and service connection for ``--watch`` and ``--record`` (``watch.py``).

    ``watch_speed`` paces a watched episode (``watch.Pacer``; 0: no pacing).

    With ``--watch`` and ``--model-dir`` the in-process service is served on the watch
    address (with the scene route) and the drive plans through it over loopback, so the
    page, its watch and the scenes share one origin; with ``--url`` the watch address
    serves the scenes alone and the page is the service's. Servers close with ``stack``.
    """
    if watch is None and record_dir is None:
        return None, ServiceConnection
    hub = None if watch is None else SceneHub()
    plan_target = target
    url: Callable[[SceneEntry], str] | None = None
    if watch is not None:
        if target is not None and target.model_dir is not None and config.needs_service:
            from service.app import create_app
            from service.cli import uvicorn_options

            settings = in_process_settings(target.model_dir, target.intra_op_threads)
            app = create_app(settings)
            add_scene_routes(app, hub)
            server = stack.enter_context(WatchServer(app, watch, {**uvicorn_options(settings), "log_level": "warning"}))
            stack.callback(hub.shutdown)  # before the server stops: the scene sockets end, not hang
            plan_target = replace(target, url=server.url, model_dir=None)
            page, scenes = server.url, None
        else:
            server = stack.enter_context(WatchServer(scene_app(hub), watch))
            stack.callback(hub.shutdown)
            page = target.url if (target is not None and target.url is not None and config.needs_service) else server.url
            scenes = None if page == server.url else server.url
        token = None if target is None else target.api_key

        def page_url(entry: SceneEntry) -> str:
            return viewer_url(page, entry.key, entry.session_id, scenes, token)

        url = page_url

    replies: ReplyLog | None = None
    sink: Callable[[SceneEntry], EpisodeRecording] | None = None
    if record_dir is not None:
        record_dir.mkdir(parents=True, exist_ok=True)
        replies = ReplyLog()
        meta = {"seed": config.seed, "agents": config.agents, "budget_ms": config.budget_ms}

        def recorder(entry: SceneEntry) -> EpisodeRecording:
            return EpisodeRecording(record_target(record_dir, entry.key, entry.episode_id, entry.method, entry.session_id,
                                                  meta), replies)

        sink = recorder

    taps = DriveTaps(hub, sink, url, say, speed=watch_speed)
    taps.announce([SceneEntry(session_id_for(s.episode_id, m), s.episode_id, m,
                              session_id_for(s.episode_id, m) if m in SERVICE_METHODS else None)
                   for s in config.specs() for m in config.methods])

    def connect(given: ServiceTarget) -> ServiceConnection:
        # the run's target stays as given (the summary says where the model ran); the plans go to plan_target
        t = plan_target if plan_target is not None else given
        return RecordingConnection(t, replies) if replies is not None else ServiceConnection(t)

    return taps, connect


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="resworld drive", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))
