"""``resworld bench overhead``: the service's own cost per request, step by step, side by side.

    resworld bench overhead --write-docs                    # docs/BENCHMARKS.md (section "overhead") + docs/overhead.json
    resworld bench overhead --smoke --json /tmp/o.json      # a check of the code: /tmp/o.json + /tmp/o.md
    resworld bench overhead --transports websocket --json /tmp/o.json   # the websocket stream only

DESIGN section 4 wants the service overhead (HTTP, decode, state, serialisation) at
most 10 % of the tiny model time at concurrency 1. Each optimisation of the request
path is a ``Settings`` field (``service/settings.py``, "the request path's fast
implementations"); this run starts one ``resworld serve`` per cumulative step, the
first with every fast path off (the reference path), the last with the shipped
defaults, and streams the same rendered frames to each, one request at a time, in
alternating rounds (forward on even rounds, backward on odd ones), so that a burst of
load on a shared machine lands on every step alike.

Two transports carry the same frames to the same servers, one frame at a time,
waiting for each reply: ``http`` (one ``POST /v1/plan`` msgpack request per frame,
httpx on a kept-alive connection) and ``websocket`` (one msgpack binary message per
frame on ``WS /v1/sessions/{id}/stream``, one connection per session, the
``websockets`` sync client the SDK's ``SessionStream`` uses).

Per frame: the client's latency (body pre-encoded; send until the reply's last
byte), the server's ``total_ms`` (arrival to result) and model time (image + bev +
head). Overhead = client - model; overhead % = overhead / model. Per round, step and
transport also the server's CPU time per frame (all its threads, model included),
which a busy machine does not inflate the way it does wall time. Each round gives one
median per step and transport; the 95 % intervals resample whole rounds
(``bench.timing.bootstrap_ci``), and a step's change against the one before, like the
websocket against HTTP on the last step, is the paired per-round difference: an
interval that holds 0 is "within noise".

A fast path for one frame at a time must not cost throughput: in the first
``load_rounds`` rounds each step's server also takes ``load_sessions`` websocket
sessions at once, closed loop, for ``load_s`` seconds, and its frames/s are compared
step by step the same way.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import httpx
import numpy as np

from bench.timing import bootstrap_ci

DOCS_MARKDOWN = Path("docs/BENCHMARKS.md")
DOCS_JSON = Path("docs/overhead.json")
SECTION = "overhead"
TARGET_PCT = 10.0  # DESIGN section 4: service overhead <= 10 % of tiny model time


@dataclass(frozen=True)
class Step:
    """One cumulative step: the settings it changes on top of the step before."""

    key: str
    label: str
    settings: dict[str, Any]


# each step switches one more fast path on; the last one is the shipped defaults (service/settings.py)
REFERENCE = {"vectorised_checks": False, "fast_digest": False, "inline_decode_max_pixels": 0, "inline_parse_max_bytes_msgpack": 256 * 1024,
             "digest_while_running": False, "inline_decode_threads": 1, "calibration_cache_size": 0,
             "http_parser": "h11"}
STEPS: tuple[Step, ...] = (
    Step("reference", "reference path (per-camera checks, generic digest, decode pool, msgpack over 256 KiB parsed off the loop)", {}),
    Step("vectorised_checks", "+ vectorised camera checks", {"vectorised_checks": True}),
    Step("fast_digest", "+ direct replay digest", {"fast_digest": True}),
    Step("inline_decode", "+ decode on the event loop (no thread hops)", {"inline_decode_max_pixels": 600_000}),
    Step("inline_parse", "+ msgpack up to 4 MiB parsed on the loop", {"inline_parse_max_bytes_msgpack": 4 * 1024 * 1024}),
    Step("digest_while_running", "+ replay digest while the engine runs", {"digest_while_running": True}),
    Step("inline_decode_threads", "+ two threads decode an inline frame's cameras", {"inline_decode_threads": 2}),
    Step("calibration_cache", "+ a calibration seen lately is not checked again", {"calibration_cache_size": 256}),
    Step("httptools", "+ httptools parses HTTP instead of h11 (= shipped defaults)", {"http_parser": "httptools"}),
)
IMAGE_FORMATS = {"jpeg": "msgpack, binary JPEG", "raw": "msgpack, raw pixels"}
TRANSPORTS = {
    "http": "HTTP `POST /v1/plan`",
    "websocket": "websocket `/v1/sessions/{id}/stream`",
}
WS_MAX_MESSAGE_BYTES = 16 * 1024 * 1024  # the SDK's limit (clients.sdk.stream.MAX_MESSAGE_BYTES)


def step_settings(upto: int) -> dict[str, Any]:
    """The service settings of step ``upto`` (index into :data:`STEPS`): the reference plus every change up to it."""
    out = dict(REFERENCE)
    for step in STEPS[: upto + 1]:
        out.update(step.settings)
    return out


@dataclass(frozen=True)
class OverheadConfig:
    """One run. ``frames`` requests per step, format and round are timed after one untimed frame
    (the session's first: each round streams into a new session)."""

    model_dir: Path = Path("weights/tiny-export")
    rounds: int = 12
    frames: int = 12
    floor_requests: int = 10  # GET /healthz per step and round: the HTTP round trip alone
    threads: int = 0  # onnxruntime intra-op threads of every server (0: its default)
    steps: tuple[str, ...] = tuple(s.key for s in STEPS)
    image_formats: tuple[str, ...] = tuple(IMAGE_FORMATS)
    transports: tuple[str, ...] = tuple(TRANSPORTS)
    smoke: bool = False
    seed: int = 0
    load_sessions: int = 8  # websocket sessions of the load measured per step in the first load_rounds rounds (0: none)
    load_rounds: int = 4
    load_s: float = 4.0  # seconds of load per step and round
    timeline_rounds: int = 4  # rounds streamed into the instrumented shipped server (bench/serve_timeline.py; 0: none)

    def __post_init__(self) -> None:
        problems = []
        if self.rounds < 1 or self.frames < 1 or self.floor_requests < 1:
            problems.append("rounds, frames and floor_requests must be >= 1")
        if self.threads < 0:
            problems.append("threads must be >= 0")
        if self.timeline_rounds < 0:
            problems.append("timeline_rounds must be >= 0")
        if self.load_sessions < 0 or self.load_rounds < 0 or self.load_s <= 0:
            problems.append("load_sessions and load_rounds must be >= 0 and load_s > 0")
        known = [s.key for s in STEPS]
        unknown = [s for s in self.steps if s not in known]
        if unknown or not self.steps:
            problems.append(f"steps: unknown {unknown or 'none given'}; choose from {', '.join(known)}")
        elif list(self.steps) != sorted(self.steps, key=known.index) or len(set(self.steps)) != len(self.steps):
            problems.append(f"steps must be given once each, in the order {', '.join(known)}")
        bad = [f for f in self.image_formats if f not in IMAGE_FORMATS]
        if bad or not self.image_formats:
            problems.append(f"image formats: unknown {bad or 'none given'}; choose from {', '.join(IMAGE_FORMATS)}")
        bad = [t for t in self.transports if t not in TRANSPORTS]
        if bad or not self.transports:
            problems.append(f"transports: unknown {bad or 'none given'}; choose from {', '.join(TRANSPORTS)}")
        elif len(set(self.transports)) != len(self.transports):
            problems.append("transports must be given once each")
        if problems:
            raise ValueError("; ".join(problems))


# --------------------------------------------------------------------------- measuring


def _frames(model_dir: Path, count: int, seed: int) -> list[Any]:
    from resworld_data.world import RenderConfig, Scene
    from resworld_data.world.config import KEYFRAME_INTERVAL_S
    from resworld_runtime.manifest import Manifest

    m = Manifest.load(model_dir, verify=False)
    scene = Scene.generate((seed, 100), duration_s=(count - 1) * KEYFRAME_INTERVAL_S + 1e-6)
    return list(scene.frames("keyframe", RenderConfig(height=m.image_height, width=m.image_width)))[:count]


def _wire_frames(frames: list[Any], image_format: str) -> list[Any]:
    """The rendered frames as request frames, images encoded once (``StreamFrame``: no session yet)."""
    from clients.sdk import frame_from_world

    return [frame_from_world(f, image_format=image_format) for f in frames]


def _bodies(wire: list[Any], session_id: str, transport: str) -> list[bytes]:
    """The frames as pre-encoded msgpack: ``POST /v1/plan`` bodies of one frame of ``session_id``, or stream messages
    (the stream's path names the session)."""
    from clients.sdk import PlanRequest, encode, to_plan_frame, to_stream_frame

    if transport == "http":
        return [encode(PlanRequest(frames=[to_plan_frame(f, session_id)]), "msgpack") for f in wire]
    return [encode(to_stream_frame(f), "msgpack") for f in wire]


Send = Callable[[bytes], bytes]  # one body out, the reply's bytes back (raises on a refusal)


def _http_sender(client: httpx.Client) -> tuple[Send, Callable[[bytes], Any]]:
    """``POST /v1/plan`` on ``client``'s kept-alive connection, and the reply's timing."""
    from clients.sdk.wire import decode
    from service.schemas import PlanResponse

    headers = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}

    def send(body: bytes) -> bytes:
        response = client.post("/v1/plan", content=body, headers=headers)
        data = response.content
        if response.status_code != 200:
            raise RuntimeError(f"plan failed: {response.status_code} {data[:300]!r}")
        return data

    return send, lambda data: decode(data, PlanResponse, True).results[0].timing


def _ws_sender(ws: Any) -> tuple[Send, Callable[[bytes], Any]]:
    """One binary message on the open stream ``ws`` (``websockets.sync``), its reply, and the reply's timing."""
    from clients.sdk import decode_reply

    def send(message: bytes) -> bytes:
        ws.send(message)
        data = ws.recv(timeout=120.0)
        if not isinstance(data, bytes):  # a msgpack message is answered in msgpack; text is an error envelope
            raise RuntimeError(f"stream reply is text, not msgpack: {data[:300]!r}")
        return data

    return send, lambda data: decode_reply(data).timing  # an error envelope raises APIError


def _stream(send: Send, timing: Callable[[bytes], Any], bodies: list[bytes]) -> list[dict[str, float]]:
    """One frame at a time over ``send``; per frame the client latency and the server's own split (``timing``)."""
    rows = []
    for body in bodies:
        start = time.perf_counter()
        data = send(body)
        client_ms = (time.perf_counter() - start) * 1e3
        t = timing(data)
        rows.append({"client_ms": client_ms, "total_ms": t.total_ms, "model_ms": t.image_ms + t.bev_ms + t.head_ms,
                     "decode_ms": t.decode_ms, "queue_ms": t.queue_ms, "body_bytes": len(body), "reply_bytes": len(data)})
    return rows


def _ws_connect(server: Any, session_id: str) -> Any:
    """The session's stream, opened as the SDK's ``SessionStream`` opens it (``websockets`` defaults: it offers
    permessage-deflate, which the service declines)."""
    from websockets.sync.client import connect

    url = f"{server.ws_url}/v1/sessions/{session_id}/stream"
    return connect(url, additional_headers={"X-Session-Id": session_id}, max_size=WS_MAX_MESSAGE_BYTES)


def _ws_extensions(server: Any) -> list[str]:
    """The websocket extensions the server agrees to (opening a stream creates no session; none is sent)."""
    with _ws_connect(server, "extensions-check") as ws:
        return [e.name for e in ws.protocol.extensions]


def _session(server: Any, client: httpx.Client, transport: str, session_id: str, bodies: list[bytes],
             pid: int | None = None) -> tuple[list[dict[str, float]], float]:
    """Stream ``bodies`` into ``session_id`` over ``transport``: the per-frame rows and, with ``pid``,
    the server's CPU ms per frame. A websocket is opened for the session (untimed) and closed after it."""
    with ExitStack() as stack:
        if transport == "http":
            send, timing = _http_sender(client)
        else:
            send, timing = _ws_sender(stack.enter_context(_ws_connect(server, session_id)))
        before = cpu_ns(pid) if pid is not None else 0
        rows = _stream(send, timing, bodies)
        cpu_ms = (cpu_ns(pid) - before) / 1e6 / len(rows) if pid is not None else 0.0
    return rows, cpu_ms


def _load(server: Any, prefix: str, bodies: list[bytes], sessions: int, seconds: float) -> float:
    """Frames per second answered to ``sessions`` websocket streams at once, each sending its next frame as soon as
    its reply is in (closed loop), for ``seconds``. A stream that has sent every frame goes on as a new session."""
    import itertools
    import threading

    counts = [0] * sessions
    failures: list[BaseException] = []
    stop = time.perf_counter() + seconds

    def stream(k: int) -> None:
        try:
            for n in itertools.count():
                with _ws_connect(server, f"{prefix}-{k}-{n}") as ws:
                    send, _ = _ws_sender(ws)
                    for body in bodies:
                        if time.perf_counter() >= stop:
                            return
                        send(body)
                        counts[k] += 1
        except BaseException as exc:  # re-raised on the calling thread
            failures.append(exc)

    threads = [threading.Thread(target=stream, args=(k,)) for k in range(sessions)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if failures:
        raise failures[0]
    return sum(counts) / (time.perf_counter() - start)


def _floor(client: httpx.Client, n: int) -> float:
    samples = []
    for _ in range(n):
        start = time.perf_counter()
        client.get("/healthz").raise_for_status()
        samples.append((time.perf_counter() - start) * 1e3)
    return float(np.median(samples))


def cpu_ns(pid: int) -> int:
    """CPU time of every thread of process ``pid`` so far, ns (``/proc/PID/task/*/schedstat``).

    Unlike wall time it does not grow while the process waits for a core, so on a busy
    machine the change of a step shows in it when its latency is lost in the spread.
    """
    total = 0
    for stat in Path(f"/proc/{pid}/task").glob("*/schedstat"):
        try:
            total += int(stat.read_text().split()[0])
        except (OSError, ValueError, IndexError):  # a thread that ended meanwhile
            continue
    return total


def measure(cfg: OverheadConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Start one server per step, stream the rounds, return the JSON-ready result."""
    from bench.server import ServerProcess

    if not (cfg.model_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"{cfg.model_dir / 'manifest.json'} not found: export a model there first (`make ship-export`)")
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    index = {s.key: i for i, s in enumerate(STEPS)}
    steps = [STEPS[index[k]] for k in cfg.steps]
    log(f"overhead: rendering {cfg.frames + 1} frames")
    rendered = _frames(cfg.model_dir, cfg.frames + 1, cfg.seed)
    wire = {f: _wire_frames(rendered, f) for f in cfg.image_formats}
    load_format = "jpeg" if "jpeg" in cfg.image_formats else cfg.image_formats[0]
    load_bodies: list[bytes] = []
    if cfg.load_sessions and cfg.load_rounds:
        # enough for one session at 16 frames/s (8 sessions of tiny on 2 cores: about 6 each); a faster one goes on anew
        count = int(cfg.load_s * 16) + 2
        log(f"overhead: rendering {count} frames for the load")
        load_bodies = _bodies(_wire_frames(_frames(cfg.model_dir, count, cfg.seed + 1), load_format), "load", "websocket")
    loads: dict[str, list[float]] = {s.key: [] for s in steps}  # frames/s per step, one per load round
    warm = wire.get("jpeg") or _wire_frames(rendered[:2], "jpeg")
    # samples[(step, format, transport)][round] = per-frame rows of that round
    keys = [(s.key, f, t) for s in steps for f in cfg.image_formats for t in cfg.transports]
    samples: dict[tuple[str, str, str], list[list[dict[str, float]]]] = {key: [] for key in keys}
    floors: dict[str, list[float]] = {s.key: [] for s in steps}
    cpu: dict[tuple[str, str, str], list[float]] = {key: [] for key in keys}  # server CPU ms per frame, per round
    extensions: list[str] | None = None  # negotiated on the websocket (the same for every step's server)
    with ExitStack() as stack:
        servers, clients = {}, {}
        for step in steps:
            settings = {"RESWORLD_INTRA_OP_THREADS": str(cfg.threads)}
            settings.update({f"RESWORLD_{k.upper()}": str(v).lower() if isinstance(v, bool) else str(v)
                             for k, v in step_settings(index[step.key]).items()})
            log(f"overhead: starting the server of step {step.key}")
            server = stack.enter_context(ServerProcess(cfg.model_dir, settings))
            client = stack.enter_context(httpx.Client(base_url=server.url, timeout=120.0))
            for transport in cfg.transports:  # first-call allocations, excluded
                session_id = f"warm-{step.key}-{transport}"
                _session(server, client, transport, session_id, _bodies(warm[:2], session_id, transport))
            client.get("/healthz").raise_for_status()
            if "websocket" in cfg.transports and extensions is None:
                extensions = _ws_extensions(server)
            servers[step.key], clients[step.key] = server, client
        for r in range(cfg.rounds):
            order = steps if r % 2 == 0 else steps[::-1]
            transports = cfg.transports if r % 2 == 0 else cfg.transports[::-1]
            log(f"overhead: round {r + 1}/{cfg.rounds} ({' -> '.join(s.key for s in order)}; {', '.join(transports)})")
            for step in order:
                server, client = servers[step.key], clients[step.key]
                for image_format in cfg.image_formats:
                    for transport in transports:
                        session_id = f"r{r}-{step.key}-{image_format}-{transport}"
                        bodies = _bodies(wire[image_format], session_id, transport)
                        rows, cpu_ms = _session(server, client, transport, session_id, bodies, server.pid)
                        cpu[(step.key, image_format, transport)].append(cpu_ms)
                        samples[(step.key, image_format, transport)].append(rows[1:])  # the session's first frame excluded
                floors[step.key].append(_floor(client, cfg.floor_requests))
                if load_bodies and r < cfg.load_rounds:
                    loads[step.key].append(_load(server, f"load-r{r}-{step.key}", load_bodies, cfg.load_sessions, cfg.load_s))
    timeline = measure_timeline(cfg, wire, warm, log) if cfg.timeline_rounds else None
    rows = [_row(step, f, samples[(step.key, f, t)], floors[step.key], cpu[(step.key, f, t)], t)
            for t in cfg.transports for f in cfg.image_formats for step in steps]
    return {
        "generated_at": started,
        "duration_s": time.perf_counter() - t0,
        "smoke": cfg.smoke,
        "config": {k: (str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "wake": wake_probe(idle_s=_med([r["model_ms"] for r in rows]) / 1e3, repeats=10 if cfg.smoke else 100)},
        "steps": [{"key": s.key, "label": s.label, "settings": step_settings(index[s.key])} for s in steps],
        "rows": rows,
        "deltas": _deltas(rows),
        "transports": _transports(rows),
        "websocket_extensions": extensions,
        "target": _target(rows),
        "targets": _targets(rows),
        "load": _load_rows(steps, loads, cfg, load_format) if load_bodies else None,
        "timeline": timeline,
    }


def measure_timeline(cfg: OverheadConfig, wire: dict[str, list[Any]], warm: list[Any], log: Callable[[str], None]) -> dict[str, Any]:
    """Where a shipped frame's time goes: the same frames, one at a time, into one server with stage marks
    (``bench/serve_timeline.py``), ``timeline_rounds`` rounds alternating the transports' order; per transport and
    image format the median of each stage, of the span from the first mark to the reply's last byte, of the client's
    latency and of the model's time (each session's first frame excluded)."""
    import tempfile

    from resworld_fleet.process import ServerProcess

    settings = {"RESWORLD_INTRA_OP_THREADS": str(cfg.threads)}  # the shipped defaults otherwise
    with tempfile.TemporaryDirectory(prefix="resworld-timeline-") as tmp, ExitStack() as stack:
        out = Path(tmp) / "timeline.jsonl"
        launcher = [sys.executable, "-m", "bench.serve_timeline", "--out", str(out), "--"]
        log("overhead: starting the instrumented server of the shipped defaults (timeline)")
        server = stack.enter_context(ServerProcess(cfg.model_dir, settings, launcher=launcher))
        client = stack.enter_context(httpx.Client(base_url=server.url, timeout=120.0))
        for transport in cfg.transports:
            _session(server, client, transport, f"warm-timeline-{transport}", _bodies(warm[:2], f"warm-timeline-{transport}", transport))
        sent: dict[str, tuple[str, str, list[dict[str, float]]]] = {}  # session -> (format, transport, client rows)
        for r in range(cfg.timeline_rounds):
            log(f"overhead: timeline round {r + 1}/{cfg.timeline_rounds}")
            for image_format in cfg.image_formats:
                for transport in (cfg.transports if r % 2 == 0 else cfg.transports[::-1]):
                    session_id = f"timeline-r{r}-{image_format}-{transport}"
                    rows, _ = _session(server, client, transport, session_id, _bodies(wire[image_format], session_id, transport))
                    sent[session_id] = (image_format, transport, rows)
        marked: dict[str, list[dict[str, Any]]] = {}
        for line in out.read_text().splitlines():
            row = json.loads(line)
            marked.setdefault(row["session"], []).append(row)
    paths = []
    for image_format in cfg.image_formats:
        for transport in cfg.transports:
            frames = []
            for session_id, (f, t, rows) in sent.items():
                if (f, t) != (image_format, transport):
                    continue
                lines = marked.get(session_id, [])
                if len(lines) != len(rows):
                    raise RuntimeError(f"timeline: {len(lines)} marked replies for the {len(rows)} frames of {session_id}")
                frames += [(q, m) for q, m in zip(rows[1:], lines[1:])]
            stages = list(frames[0][1]["stages"])  # in the launcher's order (bench.serve_timeline.STAGES)
            paths.append({
                "transport": transport,
                "image_format": image_format,
                "frames": len(frames),
                "stages": {stage: _med([m["stages"][stage] for _, m in frames]) for stage in stages},
                "model_ms": _med([m["model_ms"] for _, m in frames]),
                "span_ms": _med([m["span_ms"] for _, m in frames]),
                "client_ms": _med([q["client_ms"] for q, _ in frames]),
                "exchange_ms": _med([q["client_ms"] - m["span_ms"] for q, m in frames]),
                "overhead_ms": _med([q["client_ms"] - m["model_ms"] for q, m in frames]),
                "server_ms": _med([m["span_ms"] - m["model_ms"] for _, m in frames]),
            })
    return {"rounds": cfg.timeline_rounds, "paths": paths}


def _python_work() -> int:
    """A fixed piece of pure Python (no memory traffic to speak of): the probe of :func:`wake_probe`."""
    x = 0
    for i in range(500):
        x += i * i
    return x


def wake_probe(idle_s: float, repeats: int = 100, clock: Callable[[], float] = time.perf_counter,
               sleep: Callable[[float], None] = time.sleep) -> dict[str, float]:
    """How fast this thread runs Python right after sleeping ``idle_s`` (a model run's length) against on a busy core.

    The service's thread sleeps while the engine runs a frame and does its stages after the run as soon as it wakes;
    where an idle core comes back slowly (a virtual machine's halted vCPU, a low clock), those stages run slower than
    the same code timed in a loop. Medians of ``repeats`` timings of :func:`_python_work` each way, microseconds.
    """
    def timed() -> float:
        start = clock()
        _python_work()
        return (clock() - start) * 1e6

    for _ in range(repeats):  # the busy core: back to back
        timed()
    hot = [timed() for _ in range(repeats)]
    after = []
    for _ in range(repeats):
        sleep(idle_s)
        after.append(timed())
    h, a = _med(hot), _med(after)
    return {"idle_ms": idle_s * 1e3, "hot_us": h, "after_idle_us": a, "ratio": a / h}


def _med(values) -> float:
    return float(np.median(np.asarray(values, dtype=np.float64)))


def _ci(per_round: np.ndarray) -> list[float] | None:
    ci = bootstrap_ci(lambda r: np.median(r, axis=1), per_round)
    return None if ci is None else [ci[0], ci[1]]


def _row(
    step: Step,
    image_format: str,
    rounds: list[list[dict[str, float]]],
    floors: list[float],
    cpu_ms: list[float] | None = None,
    transport: str = "http",
) -> dict[str, Any]:
    """One step, image format and transport: medians over every frame, per-round medians for the intervals.

    ``cpu_ms``: the server's CPU time per frame, one value per round (model included).
    """
    every = [q for rows in rounds for q in rows]

    def col(name: str, rows=every) -> np.ndarray:
        return np.array([q[name] for q in rows], dtype=np.float64)

    client, total, model, decode, queue = (col(n) for n in ("client_ms", "total_ms", "model_ms", "decode_ms", "queue_ms"))
    per_round_ms = np.array([_med(col("client_ms", rows) - col("model_ms", rows)) for rows in rounds])
    per_round_pct = np.array([_med(100.0 * (col("client_ms", rows) - col("model_ms", rows)) / col("model_ms", rows)) for rows in rounds])
    return {
        "step": step.key,
        "label": step.label,
        "image_format": image_format,
        "encoding": IMAGE_FORMATS[image_format],
        "transport": transport,
        "rounds": len(rounds),
        "requests": len(every),
        "client_ms": _med(client),
        "server_total_ms": _med(total),
        "model_ms": _med(model),
        "decode_ms": _med(decode),
        "queue_ms": _med(queue),
        "server_other_ms": _med(total - model - decode - queue),
        "client_minus_server_ms": _med(client - total),
        "overhead_ms": _med(per_round_ms),
        "overhead_ms_ci": _ci(per_round_ms),
        "overhead_pct": _med(per_round_pct),
        "overhead_pct_ci": _ci(per_round_pct),
        "overhead_pct_per_round": per_round_pct.tolist(),
        "overhead_ms_per_round": per_round_ms.tolist(),
        "client_ms_per_round": [_med(col("client_ms", rows)) for rows in rounds],
        "model_ms_per_round": [_med(col("model_ms", rows)) for rows in rounds],
        "http_floor_ms": _med(floors),
        "server_cpu_ms": _med(cpu_ms) if cpu_ms else None,
        "server_cpu_ms_ci": _ci(np.asarray(cpu_ms)) if cpu_ms else None,
        "server_cpu_ms_per_round": list(cpu_ms or []),
        "body_bytes": _med(col("body_bytes")),
        "reply_bytes": _med(col("reply_bytes")),
    }


def verdict(ci: list[float] | None, better_below: float = 0.0) -> str | None:
    """``lower`` or ``higher`` when the whole interval is on one side of ``better_below``, else ``within noise``."""
    if ci is None:
        return None
    if ci[1] < better_below:
        return "lower"
    if ci[0] > better_below:
        return "higher"
    return "within noise"


def _paired(before: dict[str, Any], after: dict[str, Any], key: str) -> tuple[float | None, list[float] | None]:
    """Median and interval of the per-round difference ``after - before`` of ``key`` (rounds paired)."""
    a, b = after.get(f"{key}_per_round", []), before.get(f"{key}_per_round", [])
    n = min(len(a), len(b))
    if n == 0:
        return None, None
    diff = np.array(a[:n]) - np.array(b[:n])
    return _med(diff), _ci(diff)


def _deltas(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each step against the one before it (same image format and transport), and the last against the first:
    the paired per-round change of overhead ms (wall clock) and of the server's CPU ms per frame."""
    out = []
    for transport, image_format in dict.fromkeys((r.get("transport", "http"), r["image_format"]) for r in rows):
        mine = [r for r in rows if r["image_format"] == image_format and r.get("transport", "http") == transport]
        pairs = list(zip(mine, mine[1:])) + ([(mine[0], mine[-1])] if len(mine) > 2 else [])  # 2 steps: one pair
        for before, after in pairs:
            delta, ci = _paired(before, after, "overhead_ms")
            cpu_delta, cpu_ci = _paired(before, after, "server_cpu_ms")
            model_delta, model_ci = _paired(before, after, "model_ms")
            client_delta, client_ci = _paired(before, after, "client_ms")
            out.append({"step": after["step"], "vs": before["step"], "image_format": image_format, "transport": transport,
                        "delta_ms": delta, "delta_ms_ci": ci, "verdict": verdict(ci), "cpu_delta_ms": cpu_delta,
                        "cpu_delta_ms_ci": cpu_ci, "cpu_verdict": verdict(cpu_ci), "model_delta_ms": model_delta,
                        "model_delta_ms_ci": model_ci, "model_verdict": verdict(model_ci), "client_delta_ms": client_delta,
                        "client_delta_ms_ci": client_ci, "client_verdict": verdict(client_ci)})
    return out


def _target_verdict(ci: list[float] | None) -> str | None:
    return {"lower": "pass", "higher": "fail", "within noise": "within noise", None: None}[verdict(ci, TARGET_PCT)]


def _transports(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per image format, the last step measured (the shipped defaults when every step ran) over each transport,
    and the paired per-round difference websocket - http of overhead % and ms (empty unless both ran)."""
    out = []
    for image_format in dict.fromkeys(r["image_format"] for r in rows):
        last = {}
        for r in rows:
            if r["image_format"] == image_format:
                last[r.get("transport", "http")] = r  # rows run through the steps in order: the last one stays
        if not {"http", "websocket"} <= set(last):
            continue
        http, ws = last["http"], last["websocket"]
        pct, pct_ci = _paired(http, ws, "overhead_pct")
        ms, ms_ci = _paired(http, ws, "overhead_ms")
        cpu, cpu_ci = _paired(http, ws, "server_cpu_ms")
        out.append({
            "step": http["step"], "image_format": image_format,
            "http_pct": http["overhead_pct"], "http_pct_ci": http["overhead_pct_ci"], "http_verdict": _target_verdict(http["overhead_pct_ci"]),
            "websocket_pct": ws["overhead_pct"], "websocket_pct_ci": ws["overhead_pct_ci"],
            "websocket_verdict": _target_verdict(ws["overhead_pct_ci"]),
            "delta_pct": pct, "delta_pct_ci": pct_ci, "delta_ms": ms, "delta_ms_ci": ms_ci, "verdict": verdict(pct_ci),
            "cpu_delta_ms": cpu, "cpu_delta_ms_ci": cpu_ci, "cpu_verdict": verdict(cpu_ci),
        })
    return out


def _target(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The DESIGN target on the last step measured with JPEG over HTTP (``POST /v1/plan``, the path users are told
    about; the shipped defaults when every step ran), else over the first transport measured."""
    jpeg = [r for r in rows if r["image_format"] == "jpeg"] or rows
    transport = "http" if any(r.get("transport", "http") == "http" for r in jpeg) else jpeg[0]["transport"]
    last = [r for r in jpeg if r.get("transport", "http") == transport][-1]
    ci = last["overhead_pct_ci"]
    return {"step": last["step"], "image_format": last["image_format"], "transport": transport, "value_pct": last["overhead_pct"],
            "ci95": ci, "target": f"<= {TARGET_PCT:g} %", "verdict": _target_verdict(ci)}


def _load_rows(steps: list[Step], loads: dict[str, list[float]], cfg: OverheadConfig, image_format: str) -> dict[str, Any]:
    """Throughput under load per step, and each step's paired per-round change against the one before (and the last
    against the first); higher is better."""
    rows = [{"step": s.key, "fps": _med(loads[s.key]), "fps_ci": _ci(np.asarray(loads[s.key])), "fps_per_round": loads[s.key]}
            for s in steps]
    pairs = list(zip(rows, rows[1:])) + ([(rows[0], rows[-1])] if len(rows) > 2 else [])
    deltas = []
    for before, after in pairs:
        delta, ci = _paired(before, after, "fps")
        deltas.append({"step": after["step"], "vs": before["step"], "delta_fps": delta, "delta_fps_ci": ci, "verdict": verdict(ci)})
    return {"sessions": cfg.load_sessions, "seconds": cfg.load_s, "rounds": min(cfg.load_rounds, cfg.rounds),
            "image_format": image_format, "rows": rows, "deltas": deltas}


def _targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The DESIGN target on the last step measured over every transport and image format, lowest overhead first."""
    last: dict[tuple[str, str], dict[str, Any]] = {}
    for r in rows:  # rows run through the steps in order: the last one stays
        last[(r.get("transport", "http"), r["image_format"])] = r
    out = [{"step": r["step"], "transport": t, "image_format": f, "overhead_ms": r["overhead_ms"], "model_ms": r["model_ms"],
            "value_pct": r["overhead_pct"], "ci95": r["overhead_pct_ci"], "verdict": _target_verdict(r["overhead_pct_ci"])}
           for (t, f), r in last.items()]
    return sorted(out, key=lambda x: x["value_pct"])


# --------------------------------------------------------------------------- the page


def _f(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _interval(ci: list[float] | None, spec: str = ".2f") -> str:
    return "-" if not ci else f"[{ci[0]:{spec}}, {ci[1]:{spec}}]"


# what each step changes in the request path (service/validation.py, service/planner.py, service/body.py)
STEP_NOTES = {
    "vectorised_checks": "the numeric checks of the six cameras (intrinsics layout and ranges, rigid `cam_to_ego`, "
    "augmentation ranges and determinant, the camera on the input image) run once on stacked arrays instead of some "
    "twenty small numpy calls per camera; a frame that fails them runs the per-camera checks, which name the first error "
    "exactly as before (`service.validation.plausible_cameras`)",
    "fast_digest": "the replay digest (a re-sent frame is answered from the replay window) is fed from the known fields, "
    "one array conversion per list instead of the generic walk's two plus a type test per element; the same bytes reach "
    "the hash, so the digest is equal (`service.validation.fast_frame_digest`)",
    "inline_decode": "a request of at most `inline_decode_max_pixels` (every tiny request of up to 4 frames) is validated "
    "and decoded on the event loop: before, the loop handed the request to a worker thread (`asyncio.to_thread`), which "
    "fanned the six cameras out to the decode pool and waited; each hand-over wakes a thread, which costs most on a busy "
    "machine. Larger requests (every official frame) still decode their cameras in parallel on the pool",
    "inline_parse": "msgpack bodies up to `inline_parse_max_bytes_msgpack` are parsed on the loop (binary images are a "
    "copy, not a decode); it changes only bodies over 256 KiB, here the raw-pixel ones (430 KiB)",
    "digest_while_running": "the replay digest (hashing the frame's image bytes: 56 KB of JPEG, 442 KB of raw pixels) is "
    "computed on the event loop while the engine thread runs the frame, instead of before the frame is queued; a frame "
    "whose timestamp a committed one has still gets it first, to be recognised as a re-send (`Prepared.digest`, "
    "`Engine.submit(while_queued=...)`). The hashing shares the cores with onnxruntime, so part of what it saves can "
    "show as a longer model time instead; the model and client columns of the step tables are the check (in a full run "
    "they are mostly within noise: the model's time varies between rounds by more than a step changes it)",
    "inline_decode_threads": "an inline frame's JPEG (or PNG) cameras are decoded by the event loop and one decode-pool "
    "worker side by side, each taking the next camera left, every image straight into its slot of the batch's array "
    "(simplejpeg lets go of the GIL while it decodes), when the request is the only one in flight and the engine is "
    "idle; raw pixels stay with the loop alone (a copy), and so does every frame under load, where a helper cost "
    "throughput (docs/architecture.md)",
    "calibration_cache": "a frame whose cameras' calibration is bit for bit one of the last 256 that passed the "
    "vectorised checks skips them (`service.validation.CheckedCalibrations`): a session's cameras rarely change, so "
    "after its first frame only the pose, the images and the rest are checked",
    "httptools": "uvicorn's httptools protocol (llhttp, in C) parses each HTTP request instead of its h11 one (pure "
    "Python), under the same connection bounds (`service.connections`, `Settings.http_parser`); it changes only the "
    "HTTP path: the head, the body's arrival in chunks and the reply's write",
}


def _against_target(pct: float | None, ci: list[float] | None, result: str | None) -> str:
    shown = {"pass": "pass", "fail": "**fail**", "within noise": "within noise"}
    return f"{_f(pct, '.1f')} {_interval(ci, '.1f')}" + (f": {shown[result]}" if result else "")


def markdown(doc: dict[str, Any], command: str) -> str:
    """The ``overhead`` section of docs/BENCHMARKS.md."""
    cfg = doc["config"]
    transports = cfg.get("transports") or ["http"]
    carried = {
        "http": "one `POST /v1/plan` msgpack request per frame (httpx, one kept-alive connection per server)",
        "websocket": "one msgpack binary message per frame on `WS /v1/sessions/{id}/stream`, one connection per session "
        "(the `websockets` sync client, the one `clients.sdk.SessionStream` uses)",
    }
    lines = [
        "## Service overhead, step by step (`resworld bench overhead`)",
        "",
        f"Generated by `{command}` on {doc['generated_at']} in {doc['duration_s']:.0f} s ({doc['machine']['cpus']} CPUs, "
        f"{doc['machine']['platform']}); the numbers are also in `{doc.get('json_path') or 'the JSON'}`. One `resworld serve` "
        f"per step (onnxruntime intra-op threads {cfg['threads']}, 0 = default), each with one more fast path of the request path on "
        "(`service/settings.py`); one session at a time streams a rendered scene at 2 Hz, one frame at a time, waiting for "
        f"each reply, {cfg['frames']} timed frames per step, image format, transport and round (the session's first frame "
        f"excluded), {cfg['rounds']} rounds alternating the order of the steps and of the transports. Transports: "
        + "; ".join(f"{TRANSPORTS[t]}: {carried[t]}" for t in transports)
        + (f". Websocket extensions the service agreed to: {', '.join(doc['websocket_extensions']) or 'none'}"
           if doc.get("websocket_extensions") is not None else "")
        + ". Medians of per-frame values, ms; overhead = client latency - model "
        "(image + bev + head), overhead % = overhead / model; intervals: 95 % bootstrap over rounds.",
        "",
    ]
    if doc.get("smoke"):
        lines += ["> **Smoke run**: a check of the benchmark code; its numbers are not measurements.", ""]
    lines += [
        "| step | transport | encoding | client ms | server total | model | decode | batching wait | other server | client extra "
        "| overhead ms [95 %] | **overhead %** [95 %] | HTTP floor | server CPU ms [95 %] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['label']} | {TRANSPORTS[r.get('transport', 'http')]} | {r['encoding']} | {_f(r['client_ms'])} "
            f"| {_f(r['server_total_ms'])} | {_f(r['model_ms'])} "
            f"| {_f(r['decode_ms'])} | {_f(r['queue_ms'])} | {_f(r['server_other_ms'])} | {_f(r['client_minus_server_ms'])} "
            f"| {_f(r['overhead_ms'])} {_interval(r['overhead_ms_ci'])} | **{_f(r['overhead_pct'], '.1f')}** "
            f"{_interval(r['overhead_pct_ci'], '.1f')} | {_f(r['http_floor_ms'])} "
            f"| {_f(r.get('server_cpu_ms'))} {_interval(r.get('server_cpu_ms_ci'))} |"
        )
    labels = {s["key"]: s["label"] for s in doc["steps"]}
    lines += ["", "Server CPU ms = CPU time of all the server's threads per frame (`/proc/PID/task/*/schedstat`), model "
              "included: the model's share is the same in every step, so its change is the service's, and unlike wall "
              "time it does not grow while the server waits for a core. HTTP floor = an empty `GET /healthz` on the "
              "step's server (the HTTP round trip alone), the same for both transports' rows. Client extra = client - server "
              "total: the server's clock starts when a request arrives, before its body is read, but when a websocket "
              "message is whole, so over the websocket it also holds the message's reception."]
    for transport in transports:
        mine = [d for d in doc["deltas"] if d.get("transport", "http") == transport]
        if not mine:
            continue
        lines += ["", f"Each step against the one before (and the last against the reference), {TRANSPORTS[transport]}: "
                  "the paired per-round change of overhead ms (wall clock), of the model's time and of the client's "
                  "latency (a step that moves work beside the model run can lengthen the model's time, which hides "
                  "that part of its cost from the overhead; the client's latency shows it), and of server CPU ms; an "
                  "interval that holds 0 is within noise:", "",
                  "| step | vs | encoding | overhead change ms [95 %] | verdict | model change ms [95 %] "
                  "| client change ms [95 %] | verdict | server CPU change ms [95 %] | verdict |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for d in mine:
            lines.append(f"| {d['step']} | {d['vs']} | {IMAGE_FORMATS[d['image_format']]} | {_f(d['delta_ms'], '+.2f')} "
                         f"{_interval(d['delta_ms_ci'])} | {d['verdict'] or '-'} "
                         f"| {_f(d.get('model_delta_ms'), '+.2f')} {_interval(d.get('model_delta_ms_ci'))} "
                         f"| {_f(d.get('client_delta_ms'), '+.2f')} {_interval(d.get('client_delta_ms_ci'))} "
                         f"| {d.get('client_verdict') or '-'} | {_f(d.get('cpu_delta_ms'), '+.2f')} "
                         f"{_interval(d.get('cpu_delta_ms_ci'))} | {d.get('cpu_verdict') or '-'} |")
    shown = {"pass": "pass", "fail": "**fail**", "within noise": "within noise", None: "-"}
    if doc.get("transports"):
        lines += ["", f"The two transports side by side, step `{doc['transports'][0]['step']}`: overhead % of each "
                  f"(against the target <= {TARGET_PCT:g} %) and the paired per-round difference websocket - http "
                  "(an interval that holds 0 is within noise):", "",
                  "| encoding | HTTP overhead % [95 %] | websocket overhead % [95 %] | websocket - http, points [95 %] | "
                  "ms [95 %] | verdict | server CPU change ms [95 %] |",
                  "|---|---|---|---|---|---|---|"]
        for c in doc["transports"]:
            lines.append(
                f"| {IMAGE_FORMATS[c['image_format']]} | {_against_target(c['http_pct'], c['http_pct_ci'], c['http_verdict'])} "
                f"| {_against_target(c['websocket_pct'], c['websocket_pct_ci'], c['websocket_verdict'])} "
                f"| {_f(c['delta_pct'], '+.1f')} {_interval(c['delta_pct_ci'], '.1f')} "
                f"| {_f(c['delta_ms'], '+.2f')} {_interval(c['delta_ms_ci'])} | {c['verdict'] or '-'} "
                f"| {_f(c['cpu_delta_ms'], '+.2f')} {_interval(c['cpu_delta_ms_ci'])} |"
            )
    t = doc["target"]
    lines += ["", f"Target (DESIGN section 4, service overhead {t['target']} of tiny model time at concurrency 1), step "
              f"`{t['step']}`, {TRANSPORTS[t.get('transport', 'http')]}, {IMAGE_FORMATS[t['image_format']]}: "
              f"{_f(t['value_pct'], '.1f')} % {_interval(t['ci95'], '.1f')}: {shown[t['verdict']]}. The overhead is close to "
              "a fixed cost per frame, so the share depends on how fast the model runs on the machine: the same code is "
              "a smaller share where the model is slower."]
    if len(doc.get("targets") or []) > 1:
        lines += ["", f"The target on every path, step `{doc['targets'][0]['step']}` (lowest overhead first):", "",
                  "| transport | encoding | overhead ms | model ms | overhead % [95 %] | target |", "|---|---|---|---|---|---|"]
        for x in doc["targets"]:
            lines.append(f"| {TRANSPORTS[x['transport']]} | {IMAGE_FORMATS[x['image_format']]} | {_f(x['overhead_ms'])} "
                         f"| {_f(x['model_ms'])} | {_f(x['value_pct'], '.1f')} {_interval(x['ci95'], '.1f')} "
                         f"| {TARGET_PCT:g} %: {shown[x['verdict']]} |")
    load = doc.get("load")
    if load:
        lines += ["", f"Throughput under load, each step's server: {load['sessions']} websocket sessions at once, closed loop "
                  f"(each sends its next frame when its reply is in), {IMAGE_FORMATS[load['image_format']]}, {load['seconds']:g} s "
                  f"per step in each of the first {load['rounds']} rounds; frames/s answered [95 %] and the paired per-round "
                  "change against the step before (and the last against the reference; with this few rounds an interval is "
                  "rough); a fast path that helps one frame at a time must not cost this:", "",
                  "| step | frames/s [95 %] |", "|---|---|"]
        lines += [f"| {r['step']} | {_f(r['fps'], '.1f')} {_interval(r['fps_ci'], '.1f')} |" for r in load["rows"]]
        lines += ["", "| step | vs | change frames/s [95 %] | verdict |", "|---|---|---|---|"]
        lines += [f"| {d['step']} | {d['vs']} | {_f(d['delta_fps'], '+.1f')} {_interval(d['delta_fps_ci'], '.1f')} "
                  f"| {d['verdict'] or '-'} |" for d in load["deltas"]]
    lines += ["", "What each step changes:", ""]
    for key, note in STEP_NOTES.items():
        if key in labels:
            lines.append(f"- `{key}` ({labels[key]}): {note}.")
    lines += ["", PROFILE_NOTE]
    if doc.get("timeline"):
        lines += ["", *timeline_markdown(doc["timeline"])]
    wake = doc["machine"].get("wake")
    if wake:
        lines += ["", f"Why the stages after the model run cost more here than the same code timed alone: on this machine "
                  f"a fixed piece of pure Python (`bench.overhead.wake_probe`) takes {wake['hot_us']:.1f} us back to back "
                  f"and {wake['after_idle_us']:.1f} us ({wake['ratio']:.1f}x) right after its thread slept "
                  f"{wake['idle_ms']:.1f} ms, this run's model time. The service's event loop sleeps while the engine "
                  "runs a frame and does the hand-over back, the commit, the reply and its sending as soon as it wakes, "
                  "on a core that comes back slowly (a virtual machine's vCPU halted while idle), so the overhead's "
                  "share is a property of the machine as much as of the code."]
    if "websocket" in transports:
        lines += ["", STREAM_NOTE]
    return "\n".join(lines) + "\n"


def timeline_markdown(timeline: dict[str, Any]) -> list[str]:
    """The stage table of :func:`measure_timeline`: one column per transport and image format."""
    paths = timeline["paths"]
    stages = list(dict.fromkeys(stage for p in paths for stage in p["stages"]))
    head = " | ".join(f"{TRANSPORTS[p['transport']].split(' ')[0]}, {p['image_format']}" for p in paths)
    lines = [
        f"Where a shipped frame's time goes (`bench/serve_timeline.py`): the shipped defaults in one more server with "
        f"`time.perf_counter` marks around each stage of the request path, the same frames one at a time, "
        f"rounds: {timeline['rounds']}, medians over {', '.join(str(p['frames']) for p in paths)} frames, ms. A stage "
        "runs from one mark to the next; the first is the first byte of the request (HTTP) or of the message "
        "(websocket) in uvicorn's protocol. The span ends when the reply's last byte is handed to the "
        "transport; exchange and client = client latency - span (the client library, the bytes on the loopback "
        "before the first one arrives and after the last one leaves). The marks cost a few microseconds each, so these add up to a little more than the "
        "overhead of the step tables:",
        "",
        f"| stage | {head} |",
        "|---|" + "---|" * len(paths),
    ]
    for stage in stages:
        lines.append(f"| {stage} | " + " | ".join(_f(p["stages"][stage]) if stage in p["stages"] else "-" for p in paths) + " |")
    for key, label in (("model_ms", "model (image + bev + head)"), ("server_ms", "**in the server** (span - model)"),
                       ("exchange_ms", "**exchange and client**"), ("overhead_ms", "**overhead** (client - model)"),
                       ("client_ms", "client latency")):
        lines.append(f"| {label} | " + " | ".join(_f(p[key]) for p in paths) + " |")
    return lines


# a profile of the reference path under this run's request loop; see docs/architecture.md, "Request path"
PROFILE_NOTE = (
    "Where the time went (tiny, msgpack + JPEG, one request at a time, on the 2-core machine while a training job ran, "
    "so the shares matter more than the milliseconds). The reference path under `py-spy record --threads --idle` "
    "(12 s on the server): the engine thread busy 81 % of wall time (onnxruntime 77 %), the event loop 7.6 % (the "
    "whole ASGI app 5.3 %, of it the plan route 2.5 %), the decode workers about 3 %. Per frame, timed in-process: "
    "validation and decoding 2.3 ms, of it the per-camera numeric checks 0.8 ms (0.13 ms a camera), JPEG decoding "
    "0.84 ms (0.14 ms a camera) and the replay digest 0.27 ms; the hand-over to a worker thread 0.12 to 0.16 ms plus "
    "the fan-out to the decode pool (up to eight thread wake-ups, each slow while the cores are taken); msgpack "
    "parsing and validating the body 0.06 ms; building and encoding the reply 0.08 ms. After the steps the vectorised "
    "checks take 0.17 ms for six cameras and the digest 0.17 ms. The shipped path under `py-spy record --gil` (the "
    "time some thread held the GIL): the plan route 27 % (validation and decoding 16 %), h11 parsing the request 6.6 %, "
    "the reply through the middleware 7 %, the commit 5 %, body parsing 3.7 %, the hand-over to the engine queue 2.9 %, "
    "the engine thread's Python around onnxruntime 12 %. What was left is mostly fixed per request: the HTTP exchange "
    "(h11, since replaced by httptools, and Starlette on the server, httpx in the client; an empty `GET /healthz` is the "
    "floor), six JPEG decodes, and the engine hop, which stays because inference never runs on the event loop; the "
    "stage table below has where the shipped path's time goes now."
)


STREAM_NOTE = (
    "The websocket stream under the same profiler (tiny, msgpack + JPEG, one frame at a time, shipped defaults, "
    "`py-spy record --threads --idle` on the server for 12 s, the same loaded machine). It used to cost more than HTTP: "
    "the service agreed to permessage-deflate, which `websockets` clients (the SDK's too) offer, so each 70 KB JPEG "
    "message was deflated by the client and inflated by the service before the route saw it, and every reply deflated: "
    "about 3 ms a frame in zlib (overhead 7.1 ms over the websocket against 4.2 ms from a client that offered no "
    "compression and 6.2 ms over HTTP, in one interleaved run). `resworld serve` now declines it "
    "(`ws_per_message_deflate` off in `service/cli.py`; JPEG and raw pixels do not shrink under deflate). After "
    "that the event loop is busy 6 % of wall time, 5.4 % in the stream route: 4 % validating and decoding the frame "
    "(the six JPEG decodes 2 %), 0.6 % sending the reply; parsing the message, the admission gate and the metrics are "
    "each under 0.3 %. A message takes the plan route's path (one parse, the planner with its engine hop, one reply "
    "encoding) without the HTTP exchange: no h11, no headers, and the middleware runs once per connection (its send "
    "wrapper once per reply), which is what the websocket saves against HTTP."
)


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``resworld bench overhead`` (also ``python -m bench.overhead``)."""
    d = OverheadConfig()
    parser.add_argument("--model-dir", type=Path, default=d.model_dir, help="exported model (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=None, help=f"alternating rounds (default {d.rounds}, smoke 2)")
    parser.add_argument("--frames", type=int, default=None, help=f"timed frames per step, format and round (default {d.frames}, smoke 2)")
    parser.add_argument("--threads", type=int, default=d.threads, help="server onnxruntime intra-op threads (default %(default)s)")
    parser.add_argument("--steps", type=_names, default=d.steps,
                        help=f"comma-separated cumulative steps to run, in order (default all: {','.join(d.steps)})")
    parser.add_argument("--image-formats", type=_names, default=d.image_formats,
                        help=f"comma-separated of {','.join(IMAGE_FORMATS)} (default %(default)s)")
    parser.add_argument("--transports", type=_names, default=d.transports,
                        help=f"comma-separated of {','.join(TRANSPORTS)} (default {','.join(d.transports)})")
    parser.add_argument("--load-sessions", type=int, default=None,
                        help=f"websocket sessions of the throughput load per step (default {d.load_sessions}, smoke 2; 0: no load)")
    parser.add_argument("--load-rounds", type=int, default=d.load_rounds, help=f"rounds that measure the load (default {d.load_rounds})")
    parser.add_argument("--load-s", type=float, default=None, help=f"seconds of load per step and round (default {d.load_s:g}, smoke 0.5)")
    parser.add_argument("--timeline-rounds", type=int, default=None,
                        help=f"rounds into the instrumented server of the stage table (default {d.timeline_rounds}, smoke 1; 0: none)")
    parser.add_argument("--smoke", action="store_true", help="2 rounds of 2 frames: a check of the code, not a measurement")
    parser.add_argument("--write-docs", action="store_true", help=f"rewrite the committed {DOCS_MARKDOWN} section and {DOCS_JSON}")
    parser.add_argument("--json", type=Path, default=None, help=f"write the run here (--write-docs: {DOCS_JSON})")
    parser.add_argument("--markdown", type=Path, default=None, help=f"the page to write the section into (default: beside the JSON, FILE.md; --write-docs: {DOCS_MARKDOWN})")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _names(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def config_from_args(args: argparse.Namespace) -> OverheadConfig:
    d = OverheadConfig()
    return OverheadConfig(
        model_dir=Path(args.model_dir),
        rounds=args.rounds if args.rounds is not None else (2 if args.smoke else d.rounds),
        frames=args.frames if args.frames is not None else (2 if args.smoke else d.frames),
        floor_requests=3 if args.smoke else d.floor_requests,
        load_sessions=args.load_sessions if args.load_sessions is not None else (2 if args.smoke else d.load_sessions),
        load_rounds=args.load_rounds,
        load_s=args.load_s if args.load_s is not None else (0.5 if args.smoke else d.load_s),
        timeline_rounds=args.timeline_rounds if args.timeline_rounds is not None else (1 if args.smoke else d.timeline_rounds),
        threads=args.threads,
        steps=tuple(args.steps),
        image_formats=tuple(args.image_formats),
        transports=tuple(args.transports),
        smoke=args.smoke,
    )


def output_paths(args: argparse.Namespace) -> tuple[Path, Path]:
    """(JSON, page); ValueError naming the option when the committed docs/ would be written without ``--write-docs``."""
    if args.write_docs and args.smoke:
        raise ValueError("--write-docs: a smoke run's numbers are not measurements; it cannot rewrite docs/")
    json_path = args.json or (DOCS_JSON if args.write_docs else None)
    if json_path is None:
        raise ValueError("--json: required (or --write-docs for the run that rewrites docs/)")
    page = args.markdown or (DOCS_MARKDOWN if args.write_docs else Path(json_path).with_suffix(".md"))
    if not args.write_docs:
        docs = DOCS_MARKDOWN.parent.resolve()
        for flag, path in (("--json", json_path), ("--markdown", page)):
            if Path(path).resolve().parent == docs:
                raise ValueError(f"{flag} {path}: docs/ is written by a run with --write-docs only")
    return Path(json_path), Path(page)


def command_line(args: argparse.Namespace, cfg: OverheadConfig) -> str:
    """The command that reproduces this run (the section's first line quotes it)."""
    parts = ["resworld", "bench", "overhead"]
    parts += ["--smoke"] if cfg.smoke else []
    parts += ["--write-docs"] if args.write_docs else []
    parts += ["--model-dir", str(cfg.model_dir), "--rounds", str(cfg.rounds), "--frames", str(cfg.frames), "--threads", str(cfg.threads)]
    if cfg.steps != OverheadConfig.steps:
        parts += ["--steps", ",".join(cfg.steps)]
    if cfg.image_formats != OverheadConfig.image_formats:
        parts += ["--image-formats", ",".join(cfg.image_formats)]
    if cfg.transports != OverheadConfig.transports:
        parts += ["--transports", ",".join(cfg.transports)]
    d = OverheadConfig(smoke=cfg.smoke, load_sessions=2, load_s=0.5) if cfg.smoke else OverheadConfig()  # what --smoke sets
    if (cfg.load_sessions, cfg.load_rounds, cfg.load_s) != (d.load_sessions, d.load_rounds, d.load_s):
        parts += ["--load-sessions", str(cfg.load_sessions), "--load-rounds", str(cfg.load_rounds), "--load-s", f"{cfg.load_s:g}"]
    if cfg.timeline_rounds != (1 if cfg.smoke else d.timeline_rounds):
        parts += ["--timeline-rounds", str(cfg.timeline_rounds)]
    json_path, page = output_paths(args)
    if not args.write_docs or json_path != DOCS_JSON:
        parts += ["--json", str(json_path)]
    if args.markdown is not None:
        parts += ["--markdown", str(page)]
    return shlex.join(parts)


def run_command(args: argparse.Namespace) -> int:
    """``resworld bench overhead``: measure, then write the JSON and the page's ``overhead`` section."""
    from bench.report import write_owned_section

    try:
        cfg = config_from_args(args)
        json_path, page = output_paths(args)
    except ValueError as exc:
        print(f"resworld bench overhead: {exc}", file=sys.stderr)
        return 2
    log = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    doc = measure(cfg, log)
    command = command_line(args, cfg)
    doc.update(command=command, json_path=str(json_path), markdown_path=str(page))
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    write_owned_section(page, SECTION, markdown(doc, command))
    t = doc["target"]
    for r in doc["rows"]:
        log(f"{r['step']:18s} {r['image_format']:5s} {r['transport']:9s} client {r['client_ms']:7.2f}  model {r['model_ms']:7.2f}  "
            f"overhead {r['overhead_ms']:5.2f} ms {r['overhead_pct']:5.1f} % {_interval(r['overhead_pct_ci'], '.1f')}")
    for c in doc["transports"]:
        log(f"{c['step']} {c['image_format']}: http {c['http_pct']:.1f} %, websocket {c['websocket_pct']:.1f} %, "
            f"websocket - http {c['delta_pct']:+.1f} points {_interval(c['delta_pct_ci'], '.1f')} -> {c['verdict']}")
    if doc.get("load"):
        for r in doc["load"]["rows"]:
            log(f"load {r['step']:22s} {r['fps']:6.1f} frames/s {_interval(r['fps_ci'], '.1f')}")
    for x in doc["targets"]:
        log(f"target {t['target']} ({x['transport']}, {x['image_format']}): {x['value_pct']:.1f} % {_interval(x['ci95'], '.1f')} -> {x['verdict']}")
    print(f"wrote {json_path} and the {SECTION!r} section of {page}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="resworld bench overhead", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run_command(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
