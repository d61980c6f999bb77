"""``make bench-fleet``: what session state outside the process costs, measured side by side.

    resworld bench fleet --model-dir weights/tiny-export               # docs/FLEET.md + docs/fleet.json
    resworld bench fleet --rounds 5 --load-s 8 --markdown /tmp/f.md --json /tmp/f.json   # a quick check

Three measurements, each against its baseline in the same run:

1. **Store write per frame.** One session's commit of one new frame, the way the
   planner writes through (``HistoryStore.commit``), into Redis vs into the in-process
   store, in alternating rounds, for each config and temporal mode at its real cached-entry
   size (tiny and official, warp and project; the entry shapes come from the config,
   so no official export is needed). The ratio that matters is the write against a
   tiny frame's model time, measured in the same run on the served model
   (``--model-dir``): the design's target is <= 5 %.
2. **Failover.** A fleet of two replicas behind nginx; one session streams 12 Hz frames
   through the router; the replica holding it is SIGKILLed; the first frame after the
   kill (its history loaded from the store by the other replica) against the median
   frame before it. Repeated ``--failovers`` times, each in a fresh fleet.
3. **One replica vs two** on this machine: closed-loop throughput through the router
   with ``--sessions`` sessions, alternating fleets of 1 and 2 replicas. Both share the
   same 2 cores, so this measures what replication costs here, not what it buys on
   separate machines.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import platform
import shlex
import signal
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class FleetBenchConfig:
    """One run. Times in seconds."""

    model_dir: Path = Path("weights/tiny-export")
    rounds: int = 15  # alternating rounds of the store-write measurement
    writes_per_round: int = 20
    failovers: int = 3
    frames_before_kill: int = 8
    sessions: int = 4
    load_s: float = 20.0
    load_rounds: int = 2

    def __post_init__(self) -> None:
        if min(self.rounds, self.writes_per_round, self.failovers, self.sessions, self.load_rounds) < 1:
            raise ValueError("rounds, writes_per_round, failovers, sessions and load_rounds must be >= 1")
        if self.frames_before_kill < 3 or self.load_s <= 0:
            raise ValueError("frames_before_kill must be >= 3 and load_s > 0")


def entry_shapes(config_name: str, mode: str) -> dict[str, tuple[int, ...]]:
    """The arrays one cached frame holds for a config and temporal mode (``service.engine``)."""
    from model.config import get_config

    cfg = get_config(config_name)
    im, bev = cfg.image, cfg.bev
    n = im.num_cams
    shapes: dict[str, tuple[int, ...]] = {"ego_to_global": (4, 4), "can_bus_row": (18,)}
    if mode == "warp":
        shapes["features"] = (bev.embed_dims, *bev.head_size)
    else:
        shapes["features"] = (n, im.context_channels, im.depth_bins, im.width // im.downsample)
        shapes.update(intrinsics=(n, 3, 3), cam_to_ego=(n, 4, 4), post_rot=(n, 3, 3), post_tran=(n, 3))
    return shapes


def make_entry(shapes: dict[str, tuple[int, ...]], t: float, rng: np.random.Generator):
    from service.engine import CachedFrame

    arrays = {k: rng.standard_normal(s).astype(np.float32 if k == "features" else np.float64) for k, s in shapes.items()}
    return CachedFrame(timestamp=t, **arrays)


def model_frame_ms(model_dir: Path, repeats: int = 20) -> float:
    """Median model time of one tiny frame at batch 1 (the engine, all three stages)."""
    from resworld_runtime.loader import RuntimeOptions, load_model
    from service.engine import Engine, PlanJob

    engine = Engine(load_model(model_dir, RuntimeOptions()), max_batch_size=1)
    frame = engine.dummy_frame()
    job = PlanJob(frame, [None] * (engine.num_frames - 1))
    engine.run_batch([job])
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        engine.run_batch([job])
        samples.append((time.perf_counter() - start) * 1e3)
    return float(np.median(samples))


def store_writes(cfg: FleetBenchConfig, store_url: str, log=print) -> list[dict[str, Any]]:
    """Section 1: per (config, mode), write ms into Redis vs in-process, alternating rounds."""
    from bench.timing import Timing
    from service.sessions import History, Stamp
    from service.store import LocalHistoryStore, RedisHistoryStore

    rows = []  # a 2 Hz session keeps 3 frames at steady state: each commit adds one and drops one
    for config_name in ("tiny", "official"):
        for mode in ("warp", "project"):
            shapes = entry_shapes(config_name, mode)
            rng = np.random.default_rng(0)
            entries = [make_entry(shapes, 0.5 * i, rng) for i in range(cfg.writes_per_round + 3)]

            async def rounds() -> tuple[list[float], list[float]]:
                stores = {"local": LocalHistoryStore(), "redis": RedisHistoryStore(store_url, f"bench-{config_name}-{mode}", ttl_s=300)}
                samples: dict[str, list[float]] = {"local": [], "redis": []}
                for r in range(cfg.rounds):
                    for name in (("local", "redis") if r % 2 == 0 else ("redis", "local")):
                        store, sid = stores[name], f"s{r}"
                        history, stamp = History(), None
                        spent = 0.0
                        for e in entries[: cfg.writes_per_round]:
                            new = History(entries=(history.entries + (e,))[-3:], frames_seen=history.frames_seen + 1)
                            next_stamp = Stamp.mint() if stamp is None else stamp.next()
                            start = time.perf_counter()
                            await store.commit(sid, stamp, history, new, next_stamp)
                            spent += time.perf_counter() - start
                            history, stamp = new, next_stamp
                        samples[name].append(spent / cfg.writes_per_round * 1e3)
                        await store.delete(sid)
                await stores["redis"].close()
                return samples["local"], samples["redis"]

            local, redis = asyncio.run(rounds())
            t_local, t_redis = Timing.from_samples(local), Timing.from_samples(redis)
            nbytes = entries[0].nbytes
            row = {
                "config": config_name,
                "mode": mode,
                "entry_bytes": nbytes,
                "local_ms": t_local.to_dict(),
                "redis_ms": t_redis.to_dict(),
                "redis_mb_per_s": nbytes / 1e6 / (t_redis.median_ms / 1e3),
            }
            log(f"store write {config_name}/{mode}: {nbytes / 1e6:.2f} MB, redis {t_redis.median_ms:.3f} ms, local {t_local.median_ms:.4f} ms")
            rows.append(row)
    return rows


def failover(cfg: FleetBenchConfig, log=print) -> list[dict[str, Any]]:
    """Section 2: the first frame after the serving replica dies vs the frames before."""
    import httpx

    from clients.sdk import frame_from_world
    from resworld_data.world import RenderConfig, Scene
    from resworld_fleet.supervisor import Fleet, FleetConfig
    from resworld_fleet.process import free_port

    info = json.loads((cfg.model_dir / "manifest.json").read_text())
    render = RenderConfig(height=int(info["image_height"]), width=int(info["image_width"]))
    frames = list(itertools.islice(Scene.generate(seed=0, duration_s=4.0).frames(rate="12hz", render=render), cfg.frames_before_kill + 4))
    bodies = [frame_from_world(f, session_id="failover").model_dump_json() for f in frames]
    out = []
    for k in range(cfg.failovers):
        with Fleet(FleetConfig(model_dir=cfg.model_dir, replicas=2, port=free_port()), log=lambda line: None) as fleet:
            with httpx.Client(base_url=fleet.router.url, timeout=120) as client:
                ms, served = [], []
                for i, body in enumerate(bodies):
                    if i == cfg.frames_before_kill:
                        (victim,) = [r for r in fleet.replicas if r.id == served[-1]]
                        os.kill(victim.server.pid, signal.SIGKILL)
                    start = time.perf_counter()
                    r = client.post(
                        "/v1/plan",
                        content=f'{{"frames": [{body}]}}',
                        headers={"Content-Type": "application/json", "X-Session-Id": "failover"},
                    )
                    ms.append((time.perf_counter() - start) * 1e3)
                    assert r.status_code == 200, r.text
                    served.append(r.headers["x-replica-id"])
                    if i == cfg.frames_before_kill:
                        assert r.json()["results"][0]["history"]["source"] == "store", "the failover did not load from the store"
        normal = statistics.median(ms[2 : cfg.frames_before_kill])  # the first frames warm the connection and the session
        first = ms[cfg.frames_before_kill]
        log(f"failover {k + 1}/{cfg.failovers}: first frame after the kill {first:.1f} ms, normal {normal:.1f} ms")
        out.append({"first_after_kill_ms": first, "normal_ms": normal, "ratio": first / normal})
    return out


def replicas_throughput(cfg: FleetBenchConfig, log=print) -> list[dict[str, Any]]:
    """Section 3: closed-loop throughput through the router, fleets of 1 and 2 alternating."""
    from clients.loadtest import LoadConfig, prepare_scenes
    from clients.loadtest import run as run_load
    from clients.sdk import ResWorldClient
    from resworld_fleet.supervisor import Fleet, FleetConfig
    from resworld_fleet.process import free_port

    rows: list[dict[str, Any]] = []
    scenes = None
    for r in range(cfg.load_rounds):
        for n in ((1, 2) if r % 2 == 0 else (2, 1)):
            with Fleet(FleetConfig(model_dir=cfg.model_dir, replicas=n, port=free_port()), log=lambda line: None) as fleet:
                load = LoadConfig(url=fleet.router.url, concurrency=(cfg.sessions,), soak=True, warmup_s=3.0, window_s=cfg.load_s / 4,
                                  max_duration_s=3.0 + cfg.load_s, max_requests=10**9, encoding="msgpack")  # fmt: skip
                if scenes is None:
                    with ResWorldClient(fleet.router.url) as client:
                        scenes = prepare_scenes(load, client.model(), min(4, cfg.sessions))
                (level,) = run_load(load, progress=None, scenes=scenes).levels
                s = level.summary
                rows.append({"replicas": n, "round": r, "throughput_fps": s.throughput_fps, "p50_ms": s.latency_ms.get("p50"),
                             "p99_ms": s.latency_ms.get("p99"), "errors": s.errors})  # fmt: skip
                log(f"fleet of {n}: {s.throughput_fps:.1f} frames/s, p50 {s.latency_ms.get('p50', 0):.0f} ms")
    return rows


def run(cfg: FleetBenchConfig, log=print) -> dict[str, Any]:
    from resworld_fleet.supervisor import RedisProcess

    if not (cfg.model_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"{cfg.model_dir / 'manifest.json'} not found: run `make export` first")
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    load_before = os.getloadavg()
    frame_ms = model_frame_ms(cfg.model_dir)
    log(f"tiny frame (model only, batch 1): {frame_ms:.2f} ms")
    with tempfile.TemporaryDirectory() as tmp, RedisProcess(Path(tmp)) as redis:
        writes = store_writes(cfg, redis.url, log)
    for row in writes:
        row["redis_pct_of_tiny_frame"] = 100 * row["redis_ms"]["median_ms"] / frame_ms
    fails = failover(cfg, log)
    fleets = replicas_throughput(cfg, log)
    return {
        "generated_at": started,
        "duration_s": time.perf_counter() - t0,
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": load_before, "load_after": os.getloadavg()},
        "tiny_frame_ms": frame_ms,
        "store_writes": writes,
        "failover": fails,
        "replicas": fleets,
    }


def _ms(t: dict[str, Any]) -> str:
    return f"{t['median_ms']:.3f} ({t['p25_ms']:.3f}-{t['p75_ms']:.3f})"


def markdown(doc: dict[str, Any], command: str) -> str:
    lines = [
        "# Fleet: the cost of session state outside the process",
        "",
        f"Generated by `{command}` on {doc['generated_at']} ({doc['duration_s']:.0f} s; load average "
        f"{doc['machine']['load_before'][0]:.2f} before, {doc['machine']['load_after'][0]:.2f} after; "
        f"{doc['machine']['cpus']} cores). Method: `bench/fleet.py`. Medians, interquartile range in brackets.",
        "",
        "## Store write-through per frame",
        "",
        f"One commit of one new frame (a 2 Hz session keeps 3), Redis on loopback vs the in-process store, "
        f"alternating rounds. A tiny frame's model time in the same run: **{doc['tiny_frame_ms']:.2f} ms** "
        "(target: the write <= 5 % of it).",
        "",
        "| config | mode | entry | in-process ms | Redis ms | Redis MB/s | Redis write / tiny frame | tiny frame + write, Redis / in-process |",
        "|---|---|---|---|---|---|---|---|",
    ]
    frame = doc["tiny_frame_ms"]
    for r in doc["store_writes"]:
        tiny = r["config"] == "tiny"
        per_frame = f"{(frame + r['redis_ms']['median_ms']) / (frame + r['local_ms']['median_ms']):.3f}x" if tiny else "-"
        low, high = (100 * r["redis_ms"][q] / frame for q in ("p25_ms", "p75_ms"))
        verdict = ("pass" if high <= 5 else "miss" if low > 5 else "within noise") if tiny else "scale only"
        lines.append(
            f"| {r['config']} | {r['mode']} | {r['entry_bytes'] / 1e6:.2f} MB | {_ms(r['local_ms'])} | {_ms(r['redis_ms'])} | "
            f"{r['redis_mb_per_s']:.0f} | {r['redis_pct_of_tiny_frame']:.1f} % ({verdict}) | {per_frame} |"
        )
    lines += [
        "",
        "The in-process store keeps references to the same immutable history the replica holds, so its",
        "commit costs about a microsecond; Redis copies the frame's bytes over loopback once (one round trip:",
        "a SET of the new frame's blob and one script for the version check, the dropped frame, TTLs and",
        "metadata). The official rows compare",
        "against a tiny frame only for scale: an official frame's model time is seconds on this CPU, so",
        "its write is a few percent of it at this bandwidth.",
        "",
        "## Failover: the first frame after the serving replica is killed",
        "",
        "| run | first frame after the kill, ms | normal frame, ms | ratio |",
        "|---|---|---|---|",
    ]
    for i, f in enumerate(doc["failover"], start=1):
        lines.append(f"| {i} | {f['first_after_kill_ms']:.1f} | {f['normal_ms']:.1f} | {f['ratio']:.2f}x |")
    ratios = [f["ratio"] for f in doc["failover"]]
    lines += [
        "",
        f"Median ratio {statistics.median(ratios):.2f}x. The first frame includes nginx's refused connect to the dead "
        "replica, its retry on the next one on the ring, a new upstream connection, and that replica loading the "
        "session (its cached frames' blobs) from the store before it plans.",
        "",
        "## One replica vs two on this machine",
        "",
        "| replicas | round | frames/s | p50 ms | p99 ms | errors |",
        "|---|---|---|---|---|---|",
    ]
    for r in doc["replicas"]:
        errors = sum(r["errors"].values()) if isinstance(r["errors"], dict) else r["errors"]
        lines.append(f"| {r['replicas']} | {r['round']} | {r['throughput_fps']:.1f} | {r['p50_ms']:.0f} | {r['p99_ms']:.0f} | {errors} |")
    by_n: dict[int, list[float]] = {}
    for r in doc["replicas"]:
        by_n.setdefault(r["replicas"], []).append(r["throughput_fps"])
    if 1 in by_n and 2 in by_n:
        lines += [
            "",
            f"Two replicas / one: {statistics.median(by_n[2]) / statistics.median(by_n[1]):.2f}x throughput. Both fleets share "
            "the same cores: a second replica adds no compute, only a second process in which the Python and onnxruntime "
            "parts of different requests overlap. On separate machines replicas add capacity; here they buy failover.",
        ]
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``resworld bench fleet`` (also ``python -m bench.fleet``)."""
    parser.add_argument("--model-dir", type=Path, default=FleetBenchConfig.model_dir, help="exported model (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=FleetBenchConfig.rounds, help="store-write rounds (default %(default)s)")
    parser.add_argument("--failovers", type=int, default=FleetBenchConfig.failovers, help="replicas killed (default %(default)s)")
    parser.add_argument("--sessions", type=int, default=FleetBenchConfig.sessions, help="load sessions (default %(default)s)")
    parser.add_argument("--load-s", type=float, default=FleetBenchConfig.load_s, help="load length per round, s (default %(default)s)")
    parser.add_argument("--load-rounds", type=int, default=FleetBenchConfig.load_rounds, help="(default %(default)s)")
    parser.add_argument("--markdown", type=Path, default=Path("docs/FLEET.md"), help="(default %(default)s)")
    parser.add_argument("--json", type=Path, default=Path("docs/fleet.json"), help="(default %(default)s)")


def command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this run, every flag spelled out (the page's first line quotes it)."""
    parts = ["resworld", "bench", "fleet"]
    for name in ("model_dir", "rounds", "failovers", "sessions", "load_s", "load_rounds", "markdown", "json"):
        value = getattr(args, name)
        parts += ["--" + name.replace("_", "-"), f"{value:g}" if isinstance(value, float) else str(value)]
    return shlex.join(parts)


def run_command(args: argparse.Namespace) -> int:
    """``resworld bench fleet``: run, then write the Markdown page and the JSON."""
    try:
        cfg = FleetBenchConfig(model_dir=Path(args.model_dir), rounds=args.rounds, failovers=args.failovers, sessions=args.sessions,
                               load_s=args.load_s, load_rounds=args.load_rounds)  # fmt: skip
    except ValueError as exc:
        print(f"resworld bench fleet: {exc}", file=sys.stderr)
        return 2
    doc = run(cfg, log=lambda line: print(line, file=sys.stderr, flush=True))
    Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    from bench.chaos import kept_section  # the page's Chaos section is `resworld bench chaos`'s: kept as it is

    kept = kept_section(Path(args.markdown))
    Path(args.markdown).write_text(markdown(doc, command_line(args)) + ("\n" + kept if kept else ""))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="resworld bench fleet", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run_command(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
