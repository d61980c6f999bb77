"""perf_analyzer-style load generation against a running ResWorld service.

A run is a sweep of *levels* (concurrency values, or request rates). Each level
opens fresh sessions, each streaming its own synthetic scene (``resworld_data.world``,
rendered and JPEG/PNG-encoded before anything is measured), and drives them in one
of three ways:

* **closed loop** (default): each session sends its next frame as soon as the reply
  to the previous one is back;
* **fixed frame rate** (``frame_rate_hz``): each session is a camera at that rate;
  a frame whose slot passed while the previous reply was outstanding is dropped
  (counted), as a car would drop stale frames;
* **request rate** (``request_rates``): frames arrive for the pool of ``sessions``
  at a constant or Poisson rate over all sessions; a free session takes the next
  arrival, arrivals beyond ``max_backlog`` waiting are dropped;
* **open loop** (``open_loop_rates``, perf_analyzer's request-rate mode): frames are
  sent at their scheduled times whatever the replies; each goes to an idle session,
  and a new session joins the pool when none is idle, so nothing waits on a reply.
  Outcomes are counted (``stats.count_outcomes``: 200, 503 + Retry-After, timeout
  past ``timeout_s``, other) and the p99 of the accepted requests reported.

Frames of one session are sent one at a time (the service refuses out-of-order
timestamps). After ``warmup_s`` the level is measured in windows of ``window_s``
seconds (or ``window_count`` replies) until the last ``stable_windows`` windows
are stable (``stats.is_stable``) or ``max_windows`` were taken. In ``soak`` mode and
in open loop a level runs for its whole share of ``max_duration_s`` instead (no
early stop), its windows form a timeline of p50/p99, and the server's resident
memory is sampled (``server_pid``, or ``process_resident_memory_bytes`` on
``/metrics`` where the service exports it) and fitted to a slope in MiB/min. A
request never raises: its failure is recorded by kind. Total requests and total
time are capped.
"""

from __future__ import annotations

import asyncio
import ipaddress
import math
import platform
import secrets
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np

from clients.sdk import (
    APIError,
    AsyncResWorldClient,
    AsyncSessionStream,
    ModelInfo,
    PlanFrame,
    PlanRequest,
    RetryPolicy,
    encode,
    encode_message,
    frame_from_world,
)
from clients.sdk.client import DEFAULT_URL

from .stats import (
    OutcomeCounts,
    RequestRecord,
    RssSample,
    WindowStats,
    count_outcomes,
    is_stable,
    open_loop_schedule,
    rss_slope_mib_per_min,
    spread,
    summarize,
    window_series,
)

MODES = ("closed_loop", "frame_rate", "request_rate", "open_loop")
ARRIVALS = ("poisson", "constant")
TRANSPORTS = ("http", "ws")


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class LoadConfig:
    """Everything a load-test run does. Times in seconds, rates in frames per second."""

    url: str = DEFAULT_URL
    concurrency: tuple[int, ...] = (1,)  # sessions per level; one level per value
    request_rates: tuple[float, ...] = ()  # if given: request-rate levels (over all sessions) instead
    open_loop_rates: tuple[float, ...] = ()  # if given: open-loop levels (requests/s, sent whatever the replies)
    sessions: int | None = None  # request-rate mode: session pool size (default max(concurrency))
    arrival: str = "poisson"  # request-rate mode: poisson | constant
    frame_rate_hz: float | None = None  # per-session camera rate; None = closed loop
    transport: str = "http"  # http (POST /v1/plan) | ws (one websocket per session)
    encoding: str = "json"  # json (base64 images) | msgpack (binary)
    image_format: str = "jpeg"  # jpeg | png | raw
    jpeg_quality: int = 90
    scene_rate: str | None = None  # world stream: 12hz | keyframe; default keyframe at <= 2 Hz, else 12hz
    scene_frames: int = 36  # frames pre-rendered per scene; a session loops its scene (reset at each lap)
    max_scenes: int | None = None  # render at most this many scenes (sessions share them round-robin)
    world_seed: int = 0
    warmup_s: float = 2.0
    window_s: float = 3.0
    window_count: int | None = None  # count windows: this many replies per window instead of window_s
    stability_pct: float = 10.0  # percent: max / min - 1 of the last stable_windows windows
    stable_windows: int = 3
    max_windows: int = 10
    max_window_s: float = 60.0  # a count window ends after this long regardless
    max_requests: int = 20_000  # hard cap over the whole run
    max_duration_s: float = 600.0  # hard cap over the whole run (rendering excluded)
    max_backlog: int | None = None  # request-rate mode: waiting arrivals beyond this are dropped (default 4 x sessions)
    timeout_s: float = 30.0  # per request
    ready_timeout_s: float = 30.0  # how long to wait for /readyz before giving up
    retries: int = 0  # 503 retries (Retry-After honoured); 0 records every 503
    api_key: str | None = None
    allow_remote: bool = False
    all_modes: bool = False
    seed: int = 0  # arrival process
    soak: bool = False  # run every level for its whole time share: no early stop, a p50/p99 timeline
    server_pid: int | None = None  # read the server's RSS from /proc/PID/status (same machine)
    rss_interval_s: float = 5.0  # RSS sampling period in soak and open-loop levels

    def __post_init__(self) -> None:
        problems = []
        if not self.request_rates and (not self.concurrency or min(self.concurrency) < 1):
            problems.append("concurrency values must be >= 1")
        if self.request_rates and min(self.request_rates) <= 0:
            problems.append("request rates must be > 0")
        if self.open_loop_rates and min(self.open_loop_rates) <= 0:
            problems.append("open-loop rates must be > 0")
        if self.open_loop_rates and (self.request_rates or self.frame_rate_hz is not None):
            problems.append("give open_loop_rates alone, not with request_rates or frame_rate_hz")
        if self.sessions is not None and self.sessions < 1:
            problems.append("sessions must be >= 1")
        if self.arrival not in ARRIVALS:
            problems.append(f"arrival must be one of {ARRIVALS}")
        if self.frame_rate_hz is not None and self.frame_rate_hz <= 0:
            problems.append("frame_rate_hz must be > 0")
        if self.frame_rate_hz is not None and self.request_rates:
            problems.append("give frame_rate_hz or request_rates, not both")
        if self.transport not in TRANSPORTS:
            problems.append(f"transport must be one of {TRANSPORTS}")
        if self.encoding not in ("json", "msgpack"):
            problems.append("encoding must be json or msgpack")
        if self.image_format not in ("jpeg", "png", "raw"):
            problems.append("image_format must be jpeg, png or raw")
        if self.scene_rate not in (None, "12hz", "keyframe"):
            problems.append("scene_rate must be 12hz or keyframe")
        if self.scene_frames < 2:
            problems.append("scene_frames must be >= 2")
        if self.warmup_s < 0 or self.window_s <= 0 or self.max_window_s <= 0:
            problems.append("warmup_s must be >= 0, window_s and max_window_s > 0")
        if self.window_count is not None and self.window_count < 1:
            problems.append("window_count must be >= 1")
        if not 0 < self.stability_pct < 100:
            problems.append(f"stability_pct is a percent and must be in (0, 100), got {self.stability_pct:g}")
        if self.stable_windows < 1 or self.max_windows < 1:
            problems.append("stable_windows and max_windows must be >= 1")
        if self.server_pid is not None and self.server_pid < 1:
            problems.append("server_pid must be a process id >= 1")
        if self.rss_interval_s <= 0:
            problems.append("rss_interval_s must be > 0")
        if self.max_requests < 1 or self.max_duration_s <= 0 or self.timeout_s <= 0 or self.retries < 0:
            problems.append("max_requests >= 1, max_duration_s > 0, timeout_s > 0, retries >= 0")
        if problems:
            raise ValueError("; ".join(problems))

    @property
    def mode(self) -> str:
        if self.open_loop_rates:
            return "open_loop"
        if self.request_rates:
            return "request_rate"
        return "frame_rate" if self.frame_rate_hz is not None else "closed_loop"

    @property
    def stream_rate(self) -> str:
        if self.scene_rate is not None:
            return self.scene_rate
        return "keyframe" if self.frame_rate_hz is not None and self.frame_rate_hz <= 2.0 else "12hz"

    @property
    def continuous(self) -> bool:
        """Whether a level runs for its whole time (soak, open loop) instead of until stable."""
        return self.soak or bool(self.open_loop_rates)

    def levels(self) -> list[tuple[int, float | None]]:
        """(sessions, request rate or None) per level, in run order (open loop: the first pool)."""
        if self.open_loop_rates:
            return [(self.sessions or max(self.concurrency or (1,)), float(r)) for r in self.open_loop_rates]
        if self.request_rates:
            pool = self.sessions or max(self.concurrency or (1,))
            return [(pool, float(r)) for r in self.request_rates]
        return [(int(c), None) for c in self.concurrency]

    def public(self) -> dict[str, Any]:
        """The config as JSON-ready data, API key redacted."""
        out = asdict(self)
        out["api_key"] = "***" if self.api_key else None
        out["mode"] = self.mode
        out["stream_rate"] = self.stream_rate
        return out


def check_target(url: str, allow_remote: bool = False) -> None:
    """Refuse a target that is not a loopback address unless ``allow_remote``."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"url must be http(s)://host:port, got {url!r}")
    if allow_remote:
        return
    host = parts.hostname
    if host == "localhost":
        return
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False  # a host name: not resolved, so not trusted to be local
    if not loopback:
        raise ValueError(f"{host} is not a loopback address; pass --allow-remote to load-test a remote service")


# --------------------------------------------------------------------------- results


@dataclass
class LevelResult:
    """One level of the sweep: its windows and the merge of its last ``stable_windows``."""

    name: str
    sessions: int
    request_rate: float | None
    windows: list[WindowStats]
    summary: WindowStats | None
    stable: bool
    stop_reason: str  # stable | max_windows | duration (soak, open loop) | max_requests | max_duration | no_replies
    sent: int
    warmup: WindowStats | None = None
    series: list[dict[str, float | None]] = field(default_factory=list)  # per window: start, throughput, p50, p99
    rss: list[RssSample] = field(default_factory=list)  # the server's resident memory over the level
    rss_slope_mib_per_min: float | None = None
    outcomes: OutcomeCounts | None = None  # open loop: requests sent after the warm-up, by outcome
    peak_sessions: int = 0  # open loop: the pool grows when every session is busy


@dataclass
class RunResult:
    config: dict[str, Any]
    model: dict[str, Any]
    levels: list[LevelResult]
    started_at: str
    duration_s: float
    stop_reason: str  # completed | max_requests | max_duration
    prepare_s: float  # rendering and encoding, not measured
    client: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------- frame sources


@dataclass
class SceneFrames:
    """One pre-rendered, pre-encoded scene: request frames in time order."""

    scene_id: str
    frames: list[PlanFrame]  # session id "" (set per session at send time)
    period_s: float

    @property
    def lap_s(self) -> float:
        return len(self.frames) * self.period_s


def prepare_scenes(
    cfg: LoadConfig, info: ModelInfo, count: int, log: Callable[[str], None] | None = None, world: Any = None
) -> list[SceneFrames]:
    """Render ``count`` scenes at the model's input size and encode their images (not measured).

    ``world``: a ``resworld_data.world.WorldConfig`` (default ``WorldConfig()``); scene ``i`` is seeded
    ``(cfg.world_seed, i)``.
    """
    from resworld_data.world import RenderConfig, Scene
    from resworld_data.world.config import KEYFRAME_INTERVAL_S, TICK_RATE_HZ

    render = RenderConfig(height=info.image_height, width=info.image_width)
    rate = cfg.stream_rate
    period = KEYFRAME_INTERVAL_S if rate == "keyframe" else 1.0 / TICK_RATE_HZ
    duration = (cfg.scene_frames - 1) * period + 1e-6
    scenes = []
    for i in range(count):
        if log:
            log(f"rendering scene {i + 1}/{count}: {cfg.scene_frames} frames at {rate}, 6x{render.height}x{render.width}")
        scene = Scene.generate((cfg.world_seed, i), config=world, duration_s=duration)
        frames = []
        for world_frame in scene.frames(rate, render):
            if list(world_frame.camera_names) != list(info.cameras):
                raise ValueError(f"the synthetic rig's cameras {list(world_frame.camera_names)} differ from the model's {info.cameras}")
            frames.append(frame_from_world(world_frame, session_id="pending", image_format=cfg.image_format, quality=cfg.jpeg_quality))
        scenes.append(SceneFrames(scene.scene_id, frames[: cfg.scene_frames], period))
    return scenes


# --------------------------------------------------------------------------- one level


class Budget:
    """The run's hard caps: total requests and a deadline (perf_counter seconds).

    ``level_deadline`` is the current level's share of the time: passing it ends the
    level (``check`` says ``max_duration``) but not the run; passing ``deadline`` or
    running out of requests ends the run (``reason``).
    """

    def __init__(self, max_requests: int, deadline: float):
        self.left = max_requests
        self.deadline = deadline
        self.level_deadline = math.inf
        self.reason: str | None = None  # why the whole run stopped

    def check(self) -> str | None:
        """Why sending must stop now, None while it may go on."""
        now = time.perf_counter()
        if self.reason is None and now >= self.deadline:
            self.reason = "max_duration"
        if self.reason is not None:
            return self.reason
        return "max_duration" if now >= self.level_deadline else None

    def take(self) -> bool:
        """Account for one request; False once a cap is reached."""
        if self.check() is not None:
            return False
        if self.left <= 0:
            self.reason = "max_requests"
            return False
        self.left -= 1
        return True


class _Session:
    """One session of a level: its id, scene, frame cursor and (websocket) stream."""

    def __init__(self, index: int, session_id: str, scene: SceneFrames):
        self.index = index
        self.id = session_id
        self.scene = scene
        self.cursor = 0
        self.stream: AsyncSessionStream | None = None

    def frame(self, k: int) -> PlanFrame:
        """Frame ``k`` of the endless stream: the scene looped, later laps shifted in time and reset."""
        n = len(self.scene.frames)
        lap, i = divmod(k, n)
        base = self.scene.frames[i]
        update: dict[str, Any] = {"session_id": self.id}
        if lap:
            update["timestamp"] = base.timestamp + lap * (self.scene.lap_s + self.scene.period_s)
            update["reset"] = i == 0
        return base.model_copy(update=update)


class _Level:
    """The shared state of one running level."""

    def __init__(self, cfg: LoadConfig, client: AsyncResWorldClient, budget: Budget, sessions: list[_Session]):
        self.cfg = cfg
        self.client = client
        self.budget = budget
        self.sessions = sessions
        self.records: list[RequestRecord] = []  # in completion order
        self.drops: list[float] = []  # perf_counter times of dropped frames
        self.sent = 0
        self.stop = asyncio.Event()

    async def send(self, session: _Session, k: int, due: float | None) -> None:
        """Send frame ``k`` of ``session``; record the outcome. Never raises."""
        self.sent += 1
        frame = session.frame(k)
        sent: float | None = None
        try:
            if self.cfg.transport == "ws":
                if session.stream is None:
                    session.stream = await self.client.stream(session.id).open()
                message = encode_message(frame, self.cfg.encoding, self.cfg.all_modes)
                sent = time.perf_counter()
                await session.stream.submit_encoded(message)
                result = await session.stream.receive()
            else:
                body = encode(PlanRequest(frames=[frame], all_modes=self.cfg.all_modes), self.cfg.encoding)
                sent = time.perf_counter()
                result = (await self.client.plan_body(body, session_id=session.id)).results[0]
            done = time.perf_counter()
            stand_ins = sum(1 for slot in result.history.frames[1:] if slot.stand_in)
            status = 200 if self.cfg.transport == "http" else None
            record = RequestRecord(session.index, sent, done, None, due, result.timing.model_dump(), stand_ins, status)
        except APIError as exc:
            now = time.perf_counter()
            record = RequestRecord(session.index, now if sent is None else sent, now, exc.kind, due,
                                   status=exc.status, retry_after_s=exc.retry_after_s)
        except Exception as exc:  # a request never raises: transport errors, timeouts, closed sockets
            now = time.perf_counter()
            record = RequestRecord(session.index, now if sent is None else sent, now, type(exc).__name__, due)
            if session.stream is not None:  # reconnect on the next frame
                stream, session.stream = session.stream, None
                try:
                    await asyncio.wait_for(stream.aclose(), 2.0)
                except Exception:
                    pass
        self.records.append(record)

    # ------------------------------------------------------------------ drivers

    async def closed_loop(self, session: _Session) -> None:
        while not self.stop.is_set() and self.budget.take():
            await self.send(session, session.cursor, None)
            session.cursor += 1

    async def fixed_rate(self, session: _Session, start: float, rate_hz: float) -> None:
        period = 1.0 / rate_hz
        t0 = start + period * session.index / len(self.sessions)  # staggered, not all at once
        k = 0
        while not self.stop.is_set():
            due = t0 + k * period
            now = time.perf_counter()
            if due > now:
                if await self._sleep_until(due):
                    return
            else:
                newest = int(math.floor((now - t0) / period))
                if newest > k:  # slots that passed while the previous reply was out
                    self.drops.extend([now] * (newest - k))
                    k = newest
                    due = t0 + k * period
            if not self.budget.take():
                return
            await self.send(session, k, due)
            k += 1

    async def arrivals(self, queue: asyncio.Queue, start: float, rate: float, max_backlog: int, rng: np.random.Generator) -> None:
        t = start
        while not self.stop.is_set():
            t += rng.exponential(1.0 / rate) if self.cfg.arrival == "poisson" else 1.0 / rate
            if await self._sleep_until(t):
                return
            if queue.qsize() >= max_backlog:
                self.drops.append(time.perf_counter())
            else:
                queue.put_nowait(t)

    async def rate_worker(self, session: _Session, queue: asyncio.Queue) -> None:
        while True:
            due = await queue.get()
            if due is None or self.stop.is_set() or not self.budget.take():
                return
            await self.send(session, session.cursor, due)
            session.cursor += 1

    async def open_loop(self, start: float, rate: float, rng: np.random.Generator, new_session: Callable[[], _Session]) -> None:
        """Send at the scheduled times whatever the replies; an idle session takes each frame,
        a new one (``new_session``) joins when every session is busy."""
        end = min(self.budget.level_deadline, self.budget.deadline)
        idle = list(self.sessions)
        inflight: set[asyncio.Task] = set()

        async def fire(session: _Session, due: float) -> None:
            await self.send(session, session.cursor, due)
            session.cursor += 1
            idle.append(session)

        for offset in open_loop_schedule(rate, max(end - start, 1e-3), self.cfg.arrival, rng):
            due = start + float(offset)
            if await self._sleep_until(due) or not self.budget.take():
                break
            session = idle.pop() if idle else new_session()
            task = asyncio.create_task(fire(session, due))
            inflight.add(task)
            task.add_done_callback(inflight.discard)
        if inflight:  # every request ends by its timeout: wait for the outcomes
            await asyncio.gather(*inflight, return_exceptions=True)

    async def sample_rss(self, start: float, out: list[RssSample]) -> None:
        """Append the server's RSS every ``rss_interval_s`` until the level stops."""
        while True:
            rss = await self.read_rss()
            if rss is None and not out:
                return  # no source: nothing to sample
            if rss is not None:
                out.append(RssSample(time.perf_counter() - start, rss))
            if await self._sleep_until(time.perf_counter() + self.cfg.rss_interval_s):
                return

    async def read_rss(self) -> int | None:
        """Resident bytes of the server: /proc/PID/status with ``server_pid``, else /metrics."""
        if self.cfg.server_pid is not None:
            try:
                with open(f"/proc/{self.cfg.server_pid}/status") as handle:
                    return parse_proc_rss(handle.read())
            except OSError:
                return None
        try:
            return parse_metrics_rss(await self.client.metrics())
        except Exception:  # best effort: a failed scrape is a missing sample, not a failed run
            return None

    async def _sleep_until(self, t: float) -> bool:
        """Sleep until perf_counter ``t``; True if the level stopped meanwhile."""
        while True:
            left = t - time.perf_counter()
            if self.stop.is_set():
                return True
            if left <= 0:
                return False
            try:
                await asyncio.wait_for(self.stop.wait(), left)
                return True
            except asyncio.TimeoutError:
                return False


def parse_proc_rss(status_text: str) -> int | None:
    """Bytes of ``VmRSS`` in the text of ``/proc/PID/status``; None when it is missing."""
    for line in status_text.splitlines():
        if line.startswith("VmRSS:"):
            value, unit = line.split()[1:3]
            if unit != "kB":
                raise ValueError(f"VmRSS in unexpected unit {unit!r}")
            return int(value) * 1024
    return None


def parse_metrics_rss(exposition: str) -> int | None:
    """``process_resident_memory_bytes`` from a Prometheus text exposition (the process
    collector of prometheus_client); None when the service does not export it."""
    for line in exposition.splitlines():
        if line.startswith("process_resident_memory_bytes"):
            return int(float(line.split()[-1]))
    return None


async def _wait(until: Callable[[], bool], level: _Level, poll_s: float = 0.02) -> None:
    while not until() and level.budget.check() is None:
        await asyncio.sleep(poll_s)


async def run_level(
    cfg: LoadConfig,
    client: AsyncResWorldClient,
    scenes: Sequence[SceneFrames],
    sessions: int,
    request_rate: float | None,
    budget: Budget,
    session_prefix: str,
    history_slots: int,
    progress: Callable[[str], None] | None = None,
) -> LevelResult:
    """Drive one level until stable, out of windows or out of budget; delete its sessions."""
    kind = "open" if cfg.mode == "open_loop" else "rate"
    name = f"{kind}={request_rate:.4g}/s" if request_rate is not None else f"concurrency={sessions}"
    pool = [_Session(i, f"{session_prefix}-s{i}", scenes[i % len(scenes)]) for i in range(sessions)]
    level = _Level(cfg, client, budget, pool)

    def new_session() -> _Session:
        i = len(pool)
        pool.append(_Session(i, f"{session_prefix}-s{i}", scenes[i % len(scenes)]))
        return pool[-1]

    start = time.perf_counter()
    queue: asyncio.Queue = asyncio.Queue()  # request-rate mode: arrival times waiting for a free session
    rss: list[RssSample] = []
    if cfg.mode == "open_loop":
        assert request_rate is not None, "an open-loop level has a rate"
        drivers = [level.open_loop(start, request_rate, np.random.default_rng(cfg.seed), new_session)]
    elif request_rate is not None:
        backlog = cfg.max_backlog or 4 * sessions
        rng = np.random.default_rng(cfg.seed)
        drivers = [level.arrivals(queue, start, request_rate, backlog, rng)] + [level.rate_worker(s, queue) for s in pool]
    elif cfg.frame_rate_hz is not None:
        drivers = [level.fixed_rate(s, start, cfg.frame_rate_hz) for s in pool]
    else:
        drivers = [level.closed_loop(s) for s in pool]
    tasks = [asyncio.create_task(d) for d in drivers]
    sampler = asyncio.create_task(level.sample_rss(start, rss)) if cfg.continuous else None
    if progress:
        progress(f"[{name}] {sessions} session(s), {cfg.mode.replace('_', ' ')}, warm-up {cfg.warmup_s:g} s")

    def drops_between(a: float, b: float) -> int:
        return sum(1 for t in level.drops if a <= t < b)

    await _wait(lambda: time.perf_counter() >= start + cfg.warmup_s, level)
    warm_end = time.perf_counter()
    warm = level.records[:]
    windows: list[WindowStats] = []
    slices: list[list[RequestRecord]] = []
    reason = "max_windows"
    max_windows = math.inf if cfg.continuous else cfg.max_windows
    while len(windows) < max_windows:
        if budget.check() is not None:
            reason = budget.check() or reason
            break
        w0, i0 = time.perf_counter(), len(level.records)
        if cfg.window_count is not None:
            count = cfg.window_count
            await _wait(lambda: len(level.records) - i0 >= count or time.perf_counter() - w0 >= cfg.max_window_s, level)
        else:
            await _wait(lambda: time.perf_counter() >= w0 + cfg.window_s, level)
        w1 = time.perf_counter()
        recs = level.records[i0:]
        if not recs and budget.check() is not None:
            reason = budget.check() or reason
            break
        stats = summarize(recs, w0 - start, w1 - w0, drops_between(w0, w1), history_slots)
        windows.append(stats)
        slices.append(recs)
        stable = is_stable(windows, cfg.stability_pct / 100.0, cfg.stable_windows)
        if progress:
            progress(_progress_line(name, len(windows), cfg, windows, stable))
        if stable and not cfg.continuous:
            reason = "stable"
            break
        if budget.check() is not None:
            reason = budget.check() or reason
            break

    level.stop.set()
    if request_rate is not None:
        for _ in pool:
            queue.put_nowait(None)
    _, pending = await asyncio.wait(tasks, timeout=cfg.timeout_s + 2.0)
    for task in pending:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    if sampler is not None:
        await asyncio.gather(sampler, return_exceptions=True)
    await _close_sessions(client, pool)
    if cfg.continuous and reason == "max_duration":
        reason = "duration"  # a soak or open-loop level is meant to run out its time: its planned end

    # a continuous level is summarised over all its windows, a sweep level over its last ones
    n = len(windows) if cfg.continuous else min(cfg.stable_windows, len(windows))
    summary = None
    if n:
        merged = [r for recs in slices[-n:] for r in recs]
        last = windows[-n:]
        summary = summarize(merged, last[0].start_s, sum(w.duration_s for w in last), sum(w.dropped for w in last), history_slots)
    if summary is None or summary.ok == 0:
        reason = reason if reason in ("max_requests", "max_duration") else "no_replies"
    return LevelResult(
        name=name,
        sessions=sessions,
        request_rate=request_rate,
        windows=windows,
        summary=summary,
        stable=reason == "stable",
        stop_reason=reason,
        sent=level.sent,
        warmup=summarize(warm, 0.0, warm_end - start, drops_between(start, warm_end), history_slots) if warm else None,
        series=window_series(windows),
        rss=rss,
        rss_slope_mib_per_min=rss_slope_mib_per_min([r for r in rss if r.t_s >= warm_end - start]),  # warm-up growth excluded
        outcomes=count_outcomes([r for r in level.records if r.sent >= warm_end], cfg.timeout_s) if cfg.mode == "open_loop" else None,
        peak_sessions=len(pool),
    )


async def _close_sessions(client: AsyncResWorldClient, pool: Sequence[_Session]) -> None:
    """Close the streams and delete the level's sessions (best effort: the run's numbers are taken)."""
    for s in pool:
        if s.stream is not None:
            try:
                await asyncio.wait_for(s.stream.aclose(), 2.0)
            except Exception:
                pass
            s.stream = None
    for s in pool:
        try:
            await client.delete_session(s.id)
        except Exception:
            pass


def _progress_line(name: str, index: int, cfg: LoadConfig, windows: Sequence[WindowStats], stable: bool) -> str:
    w = windows[-1]
    p50 = f"{w.latency_ms['p50']:.1f}" if w.latency_ms["p50"] is not None else "-"
    p99 = f"{w.latency_ms['p99']:.1f}" if w.latency_ms["p99"] is not None else "-"
    errors = sum(w.errors.values())
    of = "" if cfg.continuous else f"/{cfg.max_windows}"
    line = f"[{name}] window {index}{of}: {w.throughput_fps:.2f} frames/s, p50 {p50} ms, p99 {p99} ms, errors {errors}"
    if w.dropped:
        line += f", dropped {w.dropped}"
    if len(windows) >= cfg.stable_windows:
        last = windows[-cfg.stable_windows :]
        thr = spread([x.throughput_fps for x in last])
        lat = spread([x.p50_ms for x in last])
        line += " - stable" if stable else f" - spread thr {_pct(thr)}, p50 {_pct(lat)}"
    return line


def _pct(x: float) -> str:
    return "inf" if not math.isfinite(x) else f"{100 * x:.0f}%"


# --------------------------------------------------------------------------- a whole run


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run(cfg: LoadConfig, progress: Callable[[str], None] | None = _stderr, scenes: Sequence[SceneFrames] | None = None) -> RunResult:
    """Check the target, read the model, pre-render the scenes, then run every level."""
    check_target(cfg.url, cfg.allow_remote)
    from clients.sdk import ResWorldClient

    with ResWorldClient(cfg.url, api_key=cfg.api_key, timeout_s=cfg.timeout_s) as sync:
        sync.wait_ready(timeout_s=cfg.ready_timeout_s)
        info = sync.model()
    t0 = time.perf_counter()
    levels = cfg.levels()
    wanted = max(s for s, _ in levels)
    if scenes is None:
        scenes = prepare_scenes(cfg, info, min(wanted, cfg.max_scenes or wanted), progress)
    prepare_s = time.perf_counter() - t0
    return asyncio.run(_run_async(cfg, info, list(scenes), prepare_s, progress))


async def _run_async(
    cfg: LoadConfig, info: ModelInfo, scenes: list[SceneFrames], prepare_s: float, progress: Callable[[str], None] | None
) -> RunResult:
    started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
    start = time.perf_counter()
    budget = Budget(cfg.max_requests, start + cfg.max_duration_s)
    tag = secrets.token_hex(3)
    levels = cfg.levels()
    biggest = max(s for s, _ in levels)
    results: list[LevelResult] = []
    retry = RetryPolicy(max_retries=cfg.retries)
    connections = biggest + 4
    if cfg.open_loop_rates:  # a connection per request in flight, or the client would queue them
        connections = max(connections, min(512, int(max(cfg.open_loop_rates) * cfg.timeout_s) + 4))
    limits = httpx.Limits(max_connections=connections, max_keepalive_connections=biggest + 4)
    async with AsyncResWorldClient(
        cfg.url, api_key=cfg.api_key, timeout_s=cfg.timeout_s, encoding=cfg.encoding, retry=retry, limits=limits
    ) as client:
        for i, (sessions, rate) in enumerate(levels):
            budget.level_deadline = math.inf
            if budget.check() is not None:
                break
            # each level gets an equal share of the time left, so a sweep reaches its last level
            budget.level_deadline = time.perf_counter() + (budget.deadline - time.perf_counter()) / (len(levels) - i)
            result = await run_level(cfg, client, scenes, sessions, rate, budget, f"loadtest-{tag}-l{i}", int(info.num_frames) - 1, progress)
            results.append(result)
    return RunResult(
        config=cfg.public(),
        model={"name": info.name, "version": info.version, "hash": info.hash, "trained": info.trained, "temporal_mode": info.temporal_mode,
               "image_size": [info.image_height, info.image_width], "num_frames": info.num_frames},
        levels=results,
        started_at=started_at,
        duration_s=time.perf_counter() - start,
        stop_reason="completed" if budget.reason is None or (cfg.continuous and budget.reason == "max_duration") else budget.reason,
        prepare_s=prepare_s,
        client={"host": socket.gethostname(), "platform": platform.platform(), "python": platform.python_version()},
    )


__all__ = ["Budget", "LevelResult", "LoadConfig", "RunResult", "SceneFrames", "check_target", "parse_metrics_rss", "parse_proc_rss",
           "prepare_scenes", "run", "run_level"]
