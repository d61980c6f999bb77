"""Sections 3, 4 and 7: the real service (``resworld serve`` on loopback, tiny model).

* **overhead** (3): one session streams a rendered synthetic scene at 2 Hz, one
  request at a time. Per request: the client's latency (body pre-encoded; from
  send until the reply's last byte), the server's ``total_ms`` (arrival to result)
  and its model time (image + bev + head). Server overhead = total - model (body
  read, parse, decode, session state, batching wait); client-observed extra =
  client - total (HTTP, reply serialisation, loopback). The headline is
  ``(client - model) / model`` with the binary (msgpack) encoding.
* **concurrency** (4): ``clients.loadtest`` (closed loop, msgpack + JPEG) at 1, 2, 4, 8
  sessions against a server with ``max_batch_size`` 1 (batching off) and 8 (on).
* **memory** (7): cached bytes per session (``GET /v1/sessions/{id}``) at 2 Hz and
  12 Hz, and the server's RSS (``/proc/PID/status``) with 1, 100, 1000 idle sessions
  of one frame each, per temporal mode.
"""

from __future__ import annotations

import time
from typing import Any

import httpx
import numpy as np

from bench.report import fmt, fmt_bytes
from bench.server import ServerProcess
from bench.timing import bootstrap_ci, ratio

ENCODING_TYPES = {"json": "application/json", "msgpack": "application/msgpack"}


def _world_frames(ctx, height: int, width: int, count: int, rate: str = "keyframe", seed: int = 100) -> list[Any]:
    """Rendered synthetic-world frames (cached per run)."""
    from resworld_data.world import RenderConfig, Scene
    from resworld_data.world.config import KEYFRAME_INTERVAL_S, TICK_RATE_HZ

    key = ("world", height, width, count, rate, seed)
    memo = ctx.memo
    if key not in memo:
        period = KEYFRAME_INTERVAL_S if rate == "keyframe" else 1.0 / TICK_RATE_HZ
        scene = Scene.generate((ctx.options.seed, seed), duration_s=(count - 1) * period + 1e-6)
        memo[key] = list(scene.frames(rate, RenderConfig(height=height, width=width)))[:count]
    return memo[key]


def _server_settings(ctx, **extra: Any) -> dict[str, str]:
    settings = {"RESWORLD_INTRA_OP_THREADS": str(ctx.threads)}
    settings.update({f"RESWORLD_{k.upper()}": str(v) for k, v in extra.items()})
    return settings


def _split(result: Any) -> dict[str, float]:
    t = result.timing
    model = t.image_ms + t.bev_ms + t.head_ms
    return {"total_ms": t.total_ms, "model_ms": model, "decode_ms": t.decode_ms, "queue_ms": t.queue_ms}


# --------------------------------------------------------------------------- 3: overhead


def _stream(url: str, bodies: list[bytes], encoding: str) -> list[dict[str, float]]:
    from clients.sdk.wire import decode
    from service.schemas import PlanResponse

    headers = {"Content-Type": ENCODING_TYPES[encoding], "Accept": ENCODING_TYPES[encoding]}
    rows = []
    with httpx.Client(base_url=url, timeout=120.0) as client:
        for body in bodies:
            start = time.perf_counter()
            response = client.post("/v1/plan", content=body, headers=headers)
            data = response.content
            client_ms = (time.perf_counter() - start) * 1e3
            if response.status_code != 200:
                raise RuntimeError(f"plan failed: {response.status_code} {data[:300]!r}")
            result = decode(data, PlanResponse, encoding == "msgpack").results[0]
            row = _split(result)
            row.update(client_ms=client_ms, body_bytes=len(body), reply_bytes=len(data))
            rows.append(row)
    return rows


def _summarise(rows: list[dict[str, float]]) -> dict[str, float]:
    """Medians of the per-request quantities (of the differences, not differences of medians)."""
    def med(values):
        return float(np.median(values)) if len(values) else None

    client = np.array([r["client_ms"] for r in rows])
    total = np.array([r["total_ms"] for r in rows])
    model = np.array([r["model_ms"] for r in rows])
    decode = np.array([r["decode_ms"] for r in rows])
    queue = np.array([r["queue_ms"] for r in rows])
    overhead = client - model
    return {
        "requests": len(rows),
        "client_ms": med(client),
        "server_total_ms": med(total),
        "model_ms": med(model),
        "decode_ms": med(decode),
        "queue_ms": med(queue),
        "server_overhead_ms": med(total - model),
        "server_other_ms": med(total - model - decode - queue),
        "client_minus_server_ms": med(client - total),
        "overhead_ms": med(overhead),
        "overhead_pct": med(100.0 * overhead / model),
        # per-request values are independent draws: resample requests
        "overhead_pct_ci": bootstrap_ci(lambda r: np.median(r, axis=1), 100.0 * overhead / model) if len(rows) else None,
        "server_overhead_pct": med(100.0 * (total - model) / model),
        "body_bytes": med([r["body_bytes"] for r in rows]),
        "reply_bytes": med([r["reply_bytes"] for r in rows]),
    }


# (label, encoding, image format)
ENCODINGS = (("JSON, base64 JPEG", "json", "jpeg"), ("msgpack, binary JPEG", "msgpack", "jpeg"), ("msgpack, raw pixels", "msgpack", "raw"))
# label -> (service settings, onnxruntime session entries); the first is the shipped configuration
SERVER_VARIANTS: dict[str, tuple[dict[str, Any], dict[str, str]]] = {
    "defaults (max_queue_delay_ms 0, allow_spinning false)": ({}, {}),
    "max_queue_delay_ms 2": ({"max_queue_delay_ms": 2}, {}),
    "allow_spinning true": ({"allow_spinning": True}, {}),
}
DEFAULT_SERVER = next(iter(SERVER_VARIANTS))


def _overhead_rows(ctx, bm, count: int, variants, encodings) -> tuple[list[dict[str, Any]], float | None]:
    """Stream ``count`` rendered frames to one server per variant; per-request medians per encoding."""
    from clients.sdk import PlanRequest, encode, frame_from_world

    m = bm.manifest
    frames = _world_frames(ctx, m.image_height, m.image_width, count)
    warm = WARMUP_FRAMES
    rows, floor = [], None
    for server_label, (extra, session_config) in variants:
        with ServerProcess(bm.model_dir, _server_settings(ctx, **extra), ctx.ort_config(session_config)) as server:
            for i, (label, encoding, image_format) in enumerate(encodings):
                if server_label != DEFAULT_SERVER and (encoding, image_format) != ("msgpack", "jpeg"):
                    continue
                sid = f"overhead-{i}"
                ctx.log(f"overhead: {bm.name}, {label}, server {server_label}, {count} frames")
                bodies = [
                    encode(PlanRequest(frames=[frame_from_world(f, session_id=sid, image_format=image_format)]), encoding)
                    for f in frames
                ]
                measured = _stream(server.url, bodies, encoding)[warm:]
                rows.append({"config": bm.cfg.name, "model": bm.name, "server": server_label, "encoding": label,
                             "wire": encoding, "image_format": image_format, **_summarise(measured)})
            if server_label == DEFAULT_SERVER:
                floor = _http_floor(server.url, 10 if ctx.smoke else 50)
    return rows, floor


WARMUP_FRAMES = 2  # session start (stand-in history) and first-call allocation


def run_overhead(ctx) -> dict[str, Any]:
    """Tiny: every encoding and server variant. Official (not in smoke): the shipped defaults, msgpack + JPEG."""
    variants = list(SERVER_VARIANTS.items())
    if ctx.smoke:
        variants = variants[:1]
    tiny = ctx.model("tiny")
    count = 6 if ctx.smoke else 40
    rows, floor = _overhead_rows(ctx, tiny, count, variants, ENCODINGS)
    headlines = {"tiny": _binary_default(rows, "tiny")}
    if not ctx.smoke:
        official = ctx.model("official")
        binary = [e for e in ENCODINGS if e[1:] == ("msgpack", "jpeg")]
        official_rows, _ = _overhead_rows(ctx, official, 10, variants[:1], binary)
        rows += official_rows
        headlines["official"] = _binary_default(rows, "official")
    # the target's number: the released network where it was measured (its model time is what the service is for)
    headline_config = "official" if "official" in headlines else "tiny"
    return {"rows": rows, "headline": headlines[headline_config], "headline_config": headline_config,
            "headlines": headlines, "frames": count, "warmup_frames": WARMUP_FRAMES, "model": tiny.name, "http_floor_ms": floor}


def _binary_default(rows: list[dict[str, Any]], config: str) -> dict[str, Any]:
    return next(r for r in rows if r["config"] == config and r["server"] == DEFAULT_SERVER
                and r["wire"] == "msgpack" and r["image_format"] == "jpeg")


def _http_floor(url: str, n: int) -> float:
    """Median round trip of ``GET /healthz``: what any request costs in HTTP alone."""
    samples = []
    with httpx.Client(base_url=url, timeout=30.0) as client:
        client.get("/healthz")
        for _ in range(n):
            start = time.perf_counter()
            client.get("/healthz").raise_for_status()
            samples.append((time.perf_counter() - start) * 1e3)
    return float(np.median(samples))


def markdown_overhead(result: dict[str, Any]) -> list[str]:
    lines = [
        f"One session, one request at a time, frames of a rendered scene at 2 Hz ({result['frames'] - result['warmup_frames']} "
        f"frames{', official 8' if 'official' in (result.get('headlines') or {}) else ''}; the first {result['warmup_frames']} "
        "of each stream excluded). Medians of per-request values, ms. "
        "Server overhead = server total - model (image + bev + head); client extra = client latency - server total; "
        "overhead % = (client - model) / model.",
        "",
        "| config | server | encoding | body | client ms | server total | model | decode | batching wait | other server "
        "| client extra | **overhead %** | server-side % |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r.get('config', 'tiny')} | {r['server']} | {r['encoding']} | {fmt_bytes(r['body_bytes'])} | {fmt(r['client_ms'])} "
            f"| {fmt(r['server_total_ms'])} | {fmt(r['model_ms'])} | {fmt(r['decode_ms'])} | {fmt(r['queue_ms'])} "
            f"| {fmt(r['server_other_ms'])} | {fmt(r['client_minus_server_ms'])} | **{fmt(r['overhead_pct'], '.1f')}** "
            f"| {fmt(r['server_overhead_pct'], '.1f')} |"
        )
    lines += ["", "Decode (validation plus JPEG decoding: on the event loop for a tiny request, cameras in parallel on the "
              "decode pool for an official one, `inline_decode_max_pixels`) counts inside the server total; the batching "
              "wait is the engine's `max_queue_delay_ms` window. An HTTP round trip alone "
              f"(`GET /healthz`) takes {fmt(result.get('http_floor_ms'))} ms. What each fast path of the request path "
              "changes, step by step and side by side: `resworld bench overhead` (its section below)."]
    heads = result.get("headlines") or {"tiny": result["headline"]}
    tiny = heads.get("tiny")
    if tiny and tiny.get("overhead_ms") is not None:
        need = 20.0 * tiny["overhead_ms"]
        text = (f"With the shipped settings and msgpack the service adds {tiny['overhead_ms']:.1f} ms per request to "
                f"{tiny['model_ms']:.1f} ms of tiny model time ({tiny['overhead_pct']:.1f} %). That cost is close to fixed per "
                f"request (HTTP, msgpack, validation, decoding six JPEGs), so 5 % of model time needs a model of at least "
                f"{need:.0f} ms per frame")
        off = heads.get("official")
        if off and off.get("overhead_ms") is not None:
            text += (f"; the official network takes {off['model_ms']:.0f} ms per frame here and the service adds "
                     f"{off['overhead_ms']:.1f} ms to it (larger images to decode): {off['overhead_pct']:.2f} %")
        lines += ["", text + f". The `service_overhead_pct` ratio is the {result.get('headline_config', 'tiny')} one."]
    return lines


# --------------------------------------------------------------------------- 4: concurrency


SWEEP_SERVERS: dict[str, tuple[dict[str, Any], dict[str, str]]] = {
    "max_batch_size 1 (batching off)": ({"max_batch_size": 1}, {}),
    "max_batch_size 8 (default)": ({"max_batch_size": 8}, {}),
    "max_batch_size 8, max_queue_delay_ms 2": ({"max_batch_size": 8, "max_queue_delay_ms": 2}, {}),
}


def run_concurrency(ctx) -> dict[str, Any]:
    from clients.loadtest import LoadConfig, prepare_scenes
    from clients.loadtest import run as run_load
    from clients.sdk import ResWorldClient

    bm = ctx.model("tiny")
    levels = (1, 2) if ctx.smoke else (1, 2, 4, 8)
    if ctx.smoke:
        timing = {"warmup_s": 0.5, "window_s": 1.0, "max_windows": 1, "stable_windows": 1, "scene_frames": 6, "max_scenes": 2}
    else:
        timing = {"warmup_s": 2.0, "window_s": 3.0, "max_windows": 6, "stable_windows": 3, "scene_frames": 24, "max_scenes": 4}
    servers = list(SWEEP_SERVERS.items())[: 2 if ctx.smoke else None]
    rows, scenes = [], None
    for label, (extra, session_config) in servers:
        with ServerProcess(bm.model_dir, _server_settings(ctx, max_queue_size=64, **extra), ctx.ort_config(session_config)) as server:
            cfg = LoadConfig(url=server.url, concurrency=levels, encoding="msgpack", image_format="jpeg",
                             max_duration_s=60.0 if ctx.smoke else 300.0, **timing)
            if scenes is None:
                with ResWorldClient(server.url) as client:
                    info = client.model()
                ctx.log(f"concurrency: rendering {timing['max_scenes']} scenes")
                scenes = prepare_scenes(cfg, info, timing["max_scenes"])
            ctx.log(f"concurrency: {label}, sessions {levels}")
            result = run_load(cfg, progress=None, scenes=scenes)
            for level in result.levels:
                s = level.summary
                rows.append({
                    "server": label,
                    "max_batch_size": extra["max_batch_size"],
                    "sessions": level.sessions,
                    "throughput_fps": s.throughput_fps if s else None,
                    "p50_ms": s.latency_ms.get("p50") if s else None,
                    "p99_ms": s.latency_ms.get("p99") if s else None,
                    "mean_batch": s.batch_size_mean if s else None,
                    "ok": s.ok if s else 0,
                    "errors": dict(s.errors) if s else {},
                    "stable": level.stable,
                    "stop_reason": level.stop_reason,
                })
    off, on = list(SWEEP_SERVERS)[:2]
    by = {(r["server"], r["sessions"]): r for r in rows}
    gains = {str(n): ratio(by.get((on, n), {}).get("throughput_fps"), by.get((off, n), {}).get("throughput_fps")) for n in levels}
    return {"rows": rows, "batching_throughput_gain": gains, "settings": timing, "model": bm.name}


def markdown_concurrency(result: dict[str, Any]) -> list[str]:
    s = result["settings"]
    lines = [
        f"`clients.loadtest` (closed loop: each session sends its next frame when the reply is back; msgpack + JPEG; "
        f"`{result['model']}`), warm-up {s['warmup_s']} s, windows of {s['window_s']} s until {s['stable_windows']} are "
        f"stable (max {s['max_windows']}).",
        "",
        "| server | sessions | frames/s | p50 ms | p99 ms | mean batch | ok | errors | stable |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        errors = ", ".join(f"{k} {v}" for k, v in r["errors"].items()) or "0"
        lines.append(
            f"| {r['server']} | {r['sessions']} | {fmt(r['throughput_fps'], '.1f')} | {fmt(r['p50_ms'], '.1f')} "
            f"| {fmt(r['p99_ms'], '.1f')} | {fmt(r['mean_batch'], '.2f')} | {r['ok']} | {errors} | {'yes' if r['stable'] else r['stop_reason']} |"
        )
    gains = ", ".join(f"{n} sessions {fmt(g, '.2f')}x" for n, g in result["batching_throughput_gain"].items())
    lines += ["", f"Throughput with batching (max_batch_size 8, defaults) over without (1): {gains}."]
    return lines


# --------------------------------------------------------------------------- 7: memory


def _fill_sessions(url: str, frame: Any, start: int, stop: int, per_request: int = 32) -> None:
    from clients.sdk import PlanRequest, encode

    headers = {"Content-Type": ENCODING_TYPES["msgpack"], "Accept": ENCODING_TYPES["msgpack"]}
    with httpx.Client(base_url=url, timeout=300.0) as client:
        for first in range(start, stop, per_request):
            frames = [frame.model_copy(update={"session_id": f"idle-{i:05d}"}) for i in range(first, min(stop, first + per_request))]
            r = client.post("/v1/plan", content=encode(PlanRequest(frames=frames), "msgpack"), headers=headers)
            if r.status_code != 200:
                raise RuntimeError(f"filling sessions failed: {r.status_code} {r.content[:300]!r}")


def _stream_session(url: str, frames: list[Any], sid: str, period_s: float) -> dict[str, Any]:
    from clients.sdk import PlanRequest, encode

    headers = {"Content-Type": ENCODING_TYPES["msgpack"], "Accept": ENCODING_TYPES["msgpack"]}
    with httpx.Client(base_url=url, timeout=300.0) as client:
        for i, f in enumerate(frames):
            body = encode(PlanRequest(frames=[f.model_copy(update={"session_id": sid, "timestamp": i * period_s})]), "msgpack")
            r = client.post("/v1/plan", content=body, headers=headers)
            if r.status_code != 200:
                raise RuntimeError(f"stream failed: {r.status_code} {r.content[:300]!r}")
        return client.get(f"/v1/sessions/{sid}").json()


def run_memory(ctx) -> dict[str, Any]:
    from clients.sdk import frame_from_world

    counts = (1, 20, 60) if ctx.smoke else (1, 100, 1000)
    modes = []
    for mode in ("warp", "project"):
        bm = ctx.model("tiny", mode)
        m = bm.manifest
        world = _world_frames(ctx, m.image_height, m.image_width, 1)[0]
        frame = frame_from_world(world, session_id="idle", image_format="raw")
        settings = _server_settings(ctx, max_sessions=max(counts) + 16, session_ttl_s=3600)
        with ServerProcess(bm.model_dir, settings, ctx.ort_config()) as server:
            time.sleep(0.5)
            baseline = server.rss()
            series, filled = [], 0
            for n in counts:
                ctx.log(f"memory ({mode}): filling {n} sessions")
                _fill_sessions(server.url, frame, filled, n)
                filled = n
                time.sleep(0.3)
                rss = server.rss()
                series.append({"sessions": n, "rss_bytes": rss.get("VmRSS"), "rss_anon_bytes": rss.get("RssAnon"), "peak_rss_bytes": rss.get("VmHWM")})
            one = httpx.get(f"{server.url}/v1/sessions/idle-00000", timeout=30).json()
            per_session = one["cached_bytes"]
            # steady state of one streaming session: how many frames its history horizon keeps
            t = int(m.num_frames)
            steady = {}
            for label, period, n_frames in (("2 Hz", 0.5, t + 3), ("12 Hz", 1.0 / 12, 24)):
                ctx.log(f"memory ({mode}): one session streaming at {label}")
                frames = [frame] * n_frames
                info = _stream_session(server.url, frames, f"steady-{label.replace(' ', '')}", period)
                steady[label] = {"history_length": info["history_length"], "cached_bytes": info["cached_bytes"]}
        # the slope between the last two counts: the first requests also grow the allocator's and
        # onnxruntime's arenas once (a high-water mark, not per-session state)
        growth = None
        if len(series) >= 2 and series[-1]["sessions"] > series[-2]["sessions"]:
            growth = (series[-1]["rss_bytes"] - series[-2]["rss_bytes"]) / (series[-1]["sessions"] - series[-2]["sessions"])
        modes.append({
            "temporal_mode": mode,
            "model": bm.name,
            "cached_bytes_per_frame": per_session,
            "steady_state": steady,
            "rss_baseline_bytes": baseline.get("VmRSS"),
            "rss": series,
            "rss_growth_per_session_bytes": growth,
            "rss_growth_vs_cached": ratio(growth, per_session),
        })
    return {"modes": modes, "counts": list(counts), "after_warmup": _rss_after_warmup(ctx)}


WARMUP_BATCH_SIZES = (1, 8)
ARENA_VARIANTS = {
    "arena on": {"enable_cpu_mem_arena": "true"},
    "arena on, same_as_requested": {"enable_cpu_mem_arena": "true", "arena_extend_strategy": "same_as_requested"},
    "arena off": {"enable_cpu_mem_arena": "false"},
}


def _rss_after_warmup(ctx) -> list[dict[str, Any]]:
    """Server RSS once ready (warm-up at batch 1 and ``max_batch_size`` done), per config, temporal mode,
    max_batch_size and CPU-arena setting; then one frame's latency at batch 1, what the arena is for."""
    from clients.sdk import PlanRequest, encode, frame_from_world

    models = [("tiny", "warp"), ("tiny", "project")] + ([] if ctx.smoke else [("official", "project")])
    rows = []
    for config, mode in models:
        bm = ctx.model(config, mode)
        ctx.release_runtimes()
        m = bm.manifest
        world = _world_frames(ctx, m.image_height, m.image_width, 1)[0]
        frame = frame_from_world(world, session_id="rss", image_format="raw")
        for batch in WARMUP_BATCH_SIZES:
            for label, fields in ARENA_VARIANTS.items():
                ctx.log(f"memory ({bm.name}): RSS after warm-up, max_batch_size {batch}, {label}")
                settings = _server_settings(ctx, max_batch_size=batch, max_queue_size=max(64, batch))
                with ServerProcess(bm.model_dir, settings, ctx.ort_config(), ready_timeout_s=900.0, runtime_fields=fields) as server:
                    ready = server.rss()
                    latencies = []
                    with httpx.Client(timeout=600.0) as client:
                        for i in range(2 if ctx.smoke or config == "official" else 5):
                            body = encode(PlanRequest(frames=[frame.model_copy(update={"timestamp": 0.5 * i})]), "msgpack")
                            start = time.perf_counter()
                            r = client.post(f"{server.url}/v1/plan", content=body, headers={"Content-Type": ENCODING_TYPES["msgpack"], "Accept": ENCODING_TYPES["msgpack"]})
                            latencies.append((time.perf_counter() - start) * 1e3)
                            if r.status_code != 200:
                                raise RuntimeError(f"plan failed: {r.status_code} {r.content[:300]!r}")
                    after = server.rss()
                rows.append({
                    "config": config, "temporal_mode": mode, "model": bm.name, "max_batch_size": batch, "arena": label,
                    "runtime_fields": fields, "rss_after_warmup_bytes": ready.get("VmRSS"), "peak_rss_bytes": ready.get("VmHWM"),
                    "rss_after_frames_bytes": after.get("VmRSS"),
                    "frame_ms_median": float(np.median(latencies[1:] or latencies)),
                })
    return rows


def markdown_memory(result: dict[str, Any]) -> list[str]:
    lines = [
        "Cached bytes per session from `GET /v1/sessions/{id}` (`CachedFrame.nbytes`: warp keeps each frame's BEV, project "
        "its frustum plus calibration); a session keeps the frames its history horizon can still pick, "
        "(k x spacing + tolerance) back.",
        "",
        "| mode | bytes per cached frame | 2 Hz stream: frames kept, bytes | 12 Hz stream: frames kept, bytes |",
        "|---|---|---|---|",
    ]
    for m in result["modes"]:
        s2, s12 = m["steady_state"].get("2 Hz", {}), m["steady_state"].get("12 Hz", {})
        lines.append(
            f"| {m['temporal_mode']} | {fmt_bytes(m['cached_bytes_per_frame'])} | {s2.get('history_length')}, {fmt_bytes(s2.get('cached_bytes'))} "
            f"| {s12.get('history_length')}, {fmt_bytes(s12.get('cached_bytes'))} |"
        )
    counts = result["counts"]
    lines += ["", "Server RSS (`VmRSS` of the `resworld serve` process) with idle sessions of one frame each:", "",
              "| mode | after start | " + " | ".join(f"{n} sessions" for n in counts)
              + f" | RSS growth per session ({counts[-2]} -> {counts[-1]}) | growth / cached bytes |",
              "|---|---|" + "---|" * len(counts) + "---|---|"]
    for m in result["modes"]:
        cells = " | ".join(fmt_bytes(r["rss_bytes"]) for r in m["rss"])
        lines.append(f"| {m['temporal_mode']} | {fmt_bytes(m['rss_baseline_bytes'])} | {cells} | {fmt_bytes(m['rss_growth_per_session_bytes'])} "
                     f"| {fmt(m['rss_growth_vs_cached'], '.2f')} |")
    rows = result.get("after_warmup") or []
    if rows:
        lines += ["", "Server RSS once `/readyz` is ready (warm-up ran batch 1 and batch `max_batch_size`; onnxruntime's CPU "
                  "arena keeps each session's peak), then after single-frame requests, by CPU-arena setting "
                  "(`RuntimeOptions.enable_cpu_mem_arena`, `arena_extend_strategy`); client latency of those frames beside it:",
                  "", "| model | max_batch_size | arena | RSS after warm-up | peak RSS | RSS after frames | frame ms (client) |",
                  "|---|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['model']} | {r['max_batch_size']} | {r['arena']} | {fmt_bytes(r['rss_after_warmup_bytes'])} "
                         f"| {fmt_bytes(r['peak_rss_bytes'])} | {fmt_bytes(r['rss_after_frames_bytes'])} | {fmt(r['frame_ms_median'], '.1f')} |")
    return lines
