"""The serving logic behind ``/v1/plan`` and the websocket stream, framework-free.

:class:`PlanService` owns the long-lived objects of one app (manifest, engine,
session store, metrics, decode pool) and turns a list of validated frames into
:class:`service.schemas.FrameResult` s:

1. validate and decode *every* frame (decode pool, off the event loop);
2. lock the sessions involved (sorted order, per-session asyncio locks);
3. refuse out-of-order or duplicate timestamps (409) before any work;
   A frame that re-sends a committed one (same session, timestamp and content) is
   answered from the session's replay window and runs nothing;
4. per session, frame after frame in timestamp order: reset decision, history
   selection, one engine job, a finiteness check of every output; sessions run
   concurrently, so frames of different sessions share onnxruntime batches;
5. only when every frame succeeded, swap in the new session histories (within the
   byte budget).

Any error before step 5 leaves every session exactly as it was. The whole request
runs against one deadline (``request_timeout_s`` from its arrival).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from typing import Callable, Sequence

import numpy as np

from resworld_runtime.manifest import Manifest
from resworld_runtime.loader import RuntimeOptions, load_model
from service.engine import BatchStats, Engine, FrameInput, PlanJob, PlanOutput
from service.errors import Conflict, InvalidInput, NotFound, PayloadTooLarge, ServiceError, Timeout, Unavailable
from service.limits import InflightGate
from service.metrics import Metrics
from service.schemas import (
    COMMANDS,
    FrameBase,
    FrameResult,
    HistoryInfo,
    HistorySlot,
    ModeWaypoints,
    ModelInfo,
    ModelRef,
    ReadyStatus,
    SessionInfo,
    Timing,
)
from service.sessions import Admission, History, HistoryPolicy, Replay, SessionState, SessionStore, check_order
from service.store import StoreConflict, StoreError, StoreHealth, open_store
from service.settings import Settings
from service.validation import InputSpec, Prepared, join, prepare_frame
from service.watch import WatchFrame, WatchHub

log = logging.getLogger("resworld.service")


class PlanService:
    """Everything one app keeps alive; built in ``lifespan``, kept on ``app.state.service``."""

    def __init__(self, settings: Settings, manifest: Manifest, clock: Callable[[], float] = time.monotonic):
        self.settings = settings
        self.manifest = manifest
        self.metrics = Metrics(settings.max_batch_size)
        tolerance = settings.history_tolerance_s or manifest.history_tolerance_s
        self.policy = HistoryPolicy(
            num_frames=int(manifest.num_frames),
            spacing_s=float(manifest.history_spacing_s),
            tolerance_s=float(tolerance),
            gap_s=settings.history_gap_s,
            jump_m=settings.pose_jump_m,
            max_speed_mps=settings.max_speed_mps,
            max_frames=settings.max_frames_per_session,
            replay_window=settings.replay_window,
        )
        self.spec = InputSpec(
            cameras=tuple(manifest.cameras),
            image_hw=(int(manifest.image_height), int(manifest.image_width)),
            max_pixels=settings.max_pixels,
            can_bus_rotation=manifest.can_bus_rotation,
        )
        self.store = SessionStore(
            settings.max_sessions,
            settings.session_ttl_s,
            max_cached_bytes=settings.max_cached_bytes,
            retry_after_s=settings.retry_after_s,
            clock=clock,
            on_evict=lambda reason: self.metrics.evictions.labels(reason).inc(),
            on_drop=lambda sid: self.history_store.released(sid),
        )
        self.history_store = open_store(settings.store_url, manifest.model_hash, settings.session_ttl_s, settings.store_timeout_s)
        self.store_health = StoreHealth(max_backoff_s=settings.store_retry_max_s)
        self.metrics.store_up.set(1)
        self.gate = InflightGate(
            settings.max_inflight_requests,
            settings.max_inflight_bytes,
            retry_after_s=settings.retry_after_s,
            on_change=self._on_inflight,
        )
        self.engine: Engine | None = None
        self.status = "loading"
        self.detail: str | None = None
        self.decode_pool = concurrent.futures.ThreadPoolExecutor(settings.decode_threads, thread_name_prefix="resworld-decode")
        self.model_ref = ModelRef(name=manifest.model_name, version=manifest.model_version, hash=manifest.model_hash)
        self.metrics.bind(
            sessions=lambda: len(self.store),
            cached_bytes=lambda: self.store.cached_bytes,
            queue_depth=lambda: self.engine.queue_depth if self.engine else 0,
        )
        self.metrics.cached_bytes_budget.set(settings.max_cached_bytes)
        bev = manifest.config.get("bev", {})
        self.watch = WatchHub(
            settings.max_watchers,
            settings.watch_queue_frames,
            cameras=tuple(manifest.cameras),
            bev_range=(tuple(bev.get("x_range", (-30.0, 30.0))), tuple(bev.get("y_range", (-15.0, 15.0)))),
            retry_after_s=settings.retry_after_s,
            on_drop=self.metrics.watch_dropped.inc,
        )
        self.metrics.watchers.set_function(lambda: self.watch.count)

    # ------------------------------------------------------------------ lifecycle

    def load(self) -> None:
        """Build the onnxruntime sessions and warm them up (blocking; run it in a thread)."""
        s = self.settings
        try:
            runtime = load_model(
                s.model_dir,
                RuntimeOptions(
                    intra_op_threads=s.intra_op_threads,
                    inter_op_threads=s.inter_op_threads,
                    graph_optimization=s.graph_optimization,
                    allow_spinning=s.allow_spinning,
                    verify_hashes=s.verify_hashes,
                    providers=tuple(s.providers),
                    provider_options=s.provider_options,
                    io_binding=s.io_binding,
                    enable_cpu_mem_arena=self.cpu_mem_arena(),
                    arena_extend_strategy=s.arena_extend_strategy,
                ),
            )
            engine = Engine(
                runtime,
                max_batch_size=s.max_batch_size,
                max_queue_delay_s=s.max_queue_delay_ms / 1e3,
                max_queue_size=s.max_queue_size,
                retry_after_s=s.retry_after_s,
                on_batch=self._on_batch,
            )
            self.status = "warming_up"
            if s.warmup:
                engine.warm_up((1, s.max_batch_size))
            engine.start()
        except Exception as exc:
            log.exception("model load failed")
            self.status, self.detail = "failed", f"{type(exc).__name__}: {exc}"
            return
        self.engine = engine
        self.status = "ready"
        self.metrics.ready.set(1)
        log.info("model %s %s (%s, %s) ready", self.manifest.model_name, self.manifest.model_version, self.manifest.model_hash, self.manifest.temporal_mode)

    # the official input size: from here up, onnxruntime's CPU arena keeps gigabytes of warm-up peak
    ARENA_OFF_FROM_PIXELS = 256 * 704

    def cpu_mem_arena(self) -> bool:
        """The ``enable_cpu_mem_arena`` setting, or the model's default when it is unset."""
        if self.settings.enable_cpu_mem_arena is not None:
            return self.settings.enable_cpu_mem_arena
        return int(self.manifest.image_height) * int(self.manifest.image_width) < self.ARENA_OFF_FROM_PIXELS

    def close(self) -> None:
        if self.engine is not None:
            self.engine.stop()
        self.decode_pool.shutdown(wait=False, cancel_futures=True)

    async def aclose(self) -> None:
        await self.history_store.close()

    def _on_inflight(self, requests: int, nbytes: int) -> None:
        self.metrics.inflight_requests.set(requests)
        self.metrics.inflight_bytes.set(nbytes)

    def _on_batch(self, stats: BatchStats) -> None:
        self.metrics.observe_batch(stats.size, stats.image_s, stats.bev_s, stats.head_s)

    def readiness(self) -> ReadyStatus:
        detail = self.detail
        if self.status == "ready" and not self.store_health.up:
            # still ready: every replica keeps serving from its hot copies while the store is away
            detail = f"degraded: history store unreachable ({self.store_health.detail}); serving from memory"
        return ReadyStatus(ready=self.status == "ready", status=self.status, detail=detail)

    # ------------------------------------------------------------------ the history store

    def _store_failed(self, op: str, exc: Exception) -> None:
        if self.store_health.up:
            log.warning("history store %s failed, serving from memory: %s", op, exc)
        self.store_health.failed(exc)
        self.metrics.store_errors.labels(op).inc()
        self.metrics.store_up.set(0)

    def _store_ok(self) -> None:
        if not self.store_health.up:
            log.info("history store reachable again")
        self.store_health.succeeded()
        self.metrics.store_up.set(1)

    async def _timed(self, op: str, coro):
        start = time.perf_counter()
        try:
            return await coro
        finally:
            self.metrics.store_seconds.labels(op).observe(time.perf_counter() - start)

    async def sync(self, s: SessionState) -> str:
        """Bring a locked session's hot copy up to the store's; returns where its history is from.

        ``memory``: this replica's copy is current; ``store``: loaded now (this replica lacked
        the session, or another replica committed since); ``none``: no history anywhere.
        With the store unreachable, the hot copy is used as it is.
        """
        hs = self.history_store
        if hs.shared and self.store_health.may_try():
            try:
                version = await self._timed("read", hs.version(s.session_id))
                newer = version is not None and version != s.version and not (s.dirty and version < s.version)
                if newer:
                    stored = await self._timed("read", hs.load(s.session_id))
                    if stored is not None:
                        self.store.replace(s, stored.history, stored.version)
                        s.dirty = False
                        self._store_ok()
                        return "store"
                elif version is None and s.version > 0 and not s.dirty:
                    # deleted through another replica, or expired in the store: this copy is stale
                    self.store.replace(s, History(), 0)
                self._store_ok()
            except StoreError as exc:
                self._store_failed("read", exc)
        return "memory" if s.history.frames_seen else "none"

    async def _write(self, s: SessionState, new: History) -> tuple[int, str]:
        """Write a session's new history through to the store; (its new version, the reply's ``store``)."""
        hs = self.history_store
        if not self.store_health.may_try():
            s.dirty = True
            return s.version + 1, "degraded"
        try:
            # a dirty session's copy is not in the store: put all of it back, unconditionally
            expected, old = (None, History()) if s.dirty else (s.version, s.history)
            version = await self._timed("write", hs.commit(s.session_id, expected, old, new))
        except StoreConflict as exc:
            self.metrics.store_conflicts.inc()
            raise Conflict(
                f"another replica committed a frame of session {s.session_id!r} first (version {exc.current}); "
                "re-send the frame: the same frame is then answered as a replay",
                "session_id",
                code="session_conflict",
            ) from None
        except StoreError as exc:
            self._store_failed("write", exc)
            s.dirty = True
            return s.version + 1, "degraded"
        self._store_ok()
        s.dirty = False
        return version, "written" if hs.shared else "local"

    def store_status(self, s: SessionState) -> str:
        if not self.history_store.shared:
            return "local"
        return "degraded" if s.dirty else "written"

    async def resync(self) -> int:
        """Write back the sessions committed while the store was down (the sweeper calls this); returns how many."""
        if not self.history_store.shared or not self.store_health.may_try():
            return 0
        dirty = [s for s in self.store.sessions() if s.dirty]
        if not dirty and self.store_health.up:
            return 0
        try:
            await self._timed("read", self.history_store.ping())
        except StoreError as exc:
            self._store_failed("ping", exc)
            return 0
        self._store_ok()
        written = 0
        for s in dirty:
            if s.lock.locked():
                continue  # a request holds it: that request's commit writes it back
            async with s.lock:
                if not s.dirty or self.store.get(s.session_id) is not s:
                    continue
                try:
                    s.version = await self._timed("write", self.history_store.commit(s.session_id, None, History(), s.history))
                except (StoreError, StoreConflict) as exc:
                    self._store_failed("write", exc)
                    break
                s.dirty = False
                written += 1
        return written

    # ------------------------------------------------------------------ info

    def model_info(self) -> ModelInfo:
        m = self.manifest
        return ModelInfo(
            name=m.model_name,
            version=m.model_version,
            hash=m.model_hash,
            trained=bool(m.trained),
            weights_source=m.weights_source,
            state_dict_sha256=m.state_dict_sha256,
            weights_file_sha256=m.weights_file_sha256,
            temporal_mode=m.temporal_mode,
            num_frames=int(m.num_frames),
            history_spacing_s=float(m.history_spacing_s),
            history_tolerance_s=self.policy.tolerance_s,
            step_s=float(m.step_s),
            waypoint_times_s=[round(m.step_s * (i + 1), 6) for i in range(self._steps())],
            cameras=list(m.cameras),
            image_height=int(m.image_height),
            image_width=int(m.image_width),
            opset=int(m.opset),
            deform_op=m.deform_op,
            precision=dict(m.precision),
            conventions=dict(m.conventions),
            parity=dict(m.parity),
            versions=dict(m.versions),
        )

    def _steps(self) -> int:
        for spec in self.manifest.graphs["head"].outputs:
            if spec.name == "final_trajectory" and isinstance(spec.shape[-2], int):
                return int(spec.shape[-2])
        return int(self.manifest.config.get("head", {}).get("fut_steps", 6))

    async def session_info(self, session_id: str, digest: bool = False) -> SessionInfo | None:
        """A session as this replica holds it, else as the shared store holds it (any replica answers)."""
        s = self.store.get(session_id)
        stored = None
        if self.history_store.shared and self.store_health.may_try():
            try:  # read only: the hot copy is brought up to date by the session's next frame
                version = await self._timed("read", self.history_store.version(session_id))
                if version is not None and (s is None or (version > s.version and not s.dirty)):
                    stored = await self._timed("read", self.history_store.load(session_id))
            except StoreError as exc:
                self._store_failed("read", exc)
        if stored is not None:
            h, version, idle, expires, source = stored.history, stored.version, None, None, "store"
        elif s is not None:
            h, version, idle, expires = s.history, s.version, max(0.0, self.store.clock() - s.last_used), self.store.expires_in(s)
            source = "memory"
        else:
            return None
        return SessionInfo(
            session_id=session_id,
            history_length=len(h.entries),
            last_timestamp=h.last_timestamp,
            cached_bytes=h.nbytes,
            frames_seen=h.frames_seen,
            resets=h.resets,
            idle_s=idle,
            expires_in_s=expires,
            version=version,
            source=source,
            digest=h.digest() if digest else None,
        )

    async def delete_session(self, session_id: str) -> int:
        """Drop a session here and in the store (any replica may be asked); returns the bytes freed here."""
        freed, found = 0, False
        if self.store.get(session_id) is not None:
            freed, found = await self.store.delete(session_id, self.settings.request_timeout_s), True
        if self.history_store.shared:
            try:
                found = await self._timed("write", self.history_store.delete(session_id)) or found
            except StoreError as exc:
                self._store_failed("write", exc)
                raise Unavailable(
                    f"the history store is unreachable, so session {session_id!r} cannot be deleted everywhere; retry later",
                    code="store_unavailable",
                    retry_after_s=self.settings.retry_after_s,
                ) from None
        if not found:
            raise NotFound(f"no session {session_id!r}", "session_id", code="session_not_found")
        return freed

    # ------------------------------------------------------------------ planning

    def _prepare_all(self, frames: Sequence[tuple[str, FrameBase, str]]) -> list[Prepared]:
        # runs off the decode pool (asyncio.to_thread) and fans the cameras out to it: a pool
        # worker that waited on its own pool could deadlock once every worker did
        return [prepare_frame(frame, self.spec, field, self.decode_pool.map) for _, frame, field in frames]

    def deadline_for(self, arrival: float) -> float:
        """The one deadline of a request that arrived at ``arrival`` (``time.perf_counter``)."""
        return arrival + self.settings.request_timeout_s

    @staticmethod
    def remaining(deadline: float) -> float:
        """Seconds left before ``deadline``; 504 when there are none."""
        left = deadline - time.perf_counter()
        if left <= 0:
            raise Timeout("the request deadline (request_timeout_s) passed before it could finish")
        return left

    async def plan(
        self,
        frames: Sequence[tuple[str, FrameBase, str]],
        all_modes: bool,
        arrival: float | None = None,
        deadline: float | None = None,
    ) -> list[FrameResult]:
        """Plan ``frames`` given as (session id, frame, field prefix); results in input order.

        ``arrival`` and ``deadline`` are ``time.perf_counter`` values; the deadline
        defaults to ``arrival + request_timeout_s`` and bounds every wait below.
        """
        arrival = time.perf_counter() if arrival is None else arrival
        deadline = self.deadline_for(arrival) if deadline is None else deadline
        engine = self.engine
        if engine is None:
            raise Unavailable(f"the model is not ready ({self.status})", code="not_ready", retry_after_s=self.settings.retry_after_s)
        if len(frames) > self.settings.max_frames_per_request:
            raise PayloadTooLarge(
                f"{len(frames)} frames in one request; the limit is {self.settings.max_frames_per_request}",
                "frames",
                code="too_many_frames",
            )
        prepared = await asyncio.wait_for(asyncio.to_thread(self._prepare_all, frames), self.remaining(deadline))

        # per session, frames in timestamp order (stable: request order breaks no ties, duplicates are refused)
        order: dict[str, list[int]] = {}
        for i, (sid, _, _) in enumerate(frames):
            order.setdefault(sid, []).append(i)
        for sid, idx in order.items():
            idx.sort(key=lambda i: prepared[i].frame.timestamp)
            for a, b in zip(idx, idx[1:]):
                if prepared[a].frame.timestamp == prepared[b].frame.timestamp:
                    raise Conflict(
                        f"two frames of session {sid!r} in this request have timestamp {prepared[b].frame.timestamp!r}",
                        join(frames[b][2], "timestamp"),
                        code="duplicate_timestamp",
                    )

        results: dict[int, FrameResult] = {}
        replayed: set[int] = set()
        async with self.store.acquire(order, self.remaining(deadline)) as sessions:
            sources = {sid: await self.sync(sessions[sid]) for sid in order}
            for sid, idx in order.items():  # every ordering check (and replay lookup) before any work
                history = sessions[sid].history
                last = history.last_timestamp
                for i in idx:
                    replay = history.replay_of(prepared[i].frame.timestamp, prepared[i].digest)
                    if replay is not None:
                        results[i] = replay.result
                        replayed.add(i)
                        continue
                    check_order(prepared[i].frame.timestamp, last, frames[i][1].reset, join(frames[i][2], "timestamp"))
                    last = prepared[i].frame.timestamp

            updates: dict[str, History] = {}
            watched: list[tuple[str, WatchFrame]] = []  # committed frames of watched sessions

            async def run_session(sid: str, idx: list[int]) -> None:
                history = sessions[sid].history
                for i in idx:
                    if i in replayed:
                        continue
                    p = prepared[i]
                    admission = history.admit(p.frame, frames[i][1].reset, self.policy)
                    job = PlanJob(p.frame, admission.history, want_heatmap=self.watch.watching(sid))
                    out = await engine.submit(job, self.remaining(deadline))
                    problem = out.non_finite()
                    if problem is not None:
                        raise InvalidInput(
                            f"the model's {problem} is not finite for this frame (check its calibration, pose and "
                            "ego_status); nothing was committed",
                            frames[i][2] or None,
                            code="non_finite_output",
                        )
                    history = history.with_frame(admission, out.cached, self.policy)
                    result = self._result(sid, p, admission, out, (time.perf_counter() - arrival) * 1e3, len(history.entries))
                    history = history.with_replay(Replay(p.frame.timestamp, p.digest, result), self.policy)
                    results[i] = result
                    if self.watch.watching(sid):
                        watched.append((sid, self.watch.capture(result, p.frame, admission.history, history.entries, out.heatmap)))
                if history is not sessions[sid].history:  # a request of replays only commits nothing
                    updates[sid] = history

            try:
                async with asyncio.TaskGroup() as group:
                    for sid, idx in order.items():
                        group.create_task(run_session(sid, idx))
            except BaseExceptionGroup as eg:
                raise _first_service_error(eg) from None
            self.store.check_room(sessions, updates)  # 503 memory_budget before anything is written
            versions, stored = {}, {}
            for sid, history in updates.items():  # write-through, before the reply
                versions[sid], stored[sid] = await self._write(sessions[sid], history)
            self.store.commit(sessions, updates, versions)
            for sid in order:
                stored.setdefault(sid, self.store_status(sessions[sid]))
            # never waits: a slow watcher drops its oldest frames
            self.watch.publish([(sid, w.with_history(source=sources[sid], store=stored[sid])) for sid, w in watched])

        replies = []
        for i, (sid, _, _) in enumerate(frames):
            result = results[i]
            result = result.model_copy(
                update={"history": result.history.model_copy(update={"source": sources[sid], "store": stored[sid]})}
            )
            if i in replayed:
                result = result.model_copy(update={"replay": True})
                self.metrics.replays.inc()
            else:
                self.metrics.queue.observe(result.timing.queue_ms / 1e3)
                self.metrics.stage.labels("decode").observe(result.timing.decode_ms / 1e3)
                if result.history.reset:
                    self.metrics.resets.labels(result.history.reset_reason).inc()
                self.metrics.frames.inc()
            replies.append(result if all_modes else result.model_copy(update={"modes": None}))
        return replies

    def _result(
        self, sid: str, prepared: Prepared, admission: Admission, out: PlanOutput, total_ms: float, history_length: int
    ) -> FrameResult:
        """The reply for one planned frame, with every mode (a replay may ask for them later)."""
        frame = prepared.frame
        prior = np.cumsum(out.prior_trajectory, axis=-2)  # per-step offsets -> waypoints, (modes, steps, 2)
        final = np.cumsum(out.final_trajectory, axis=-2)
        cmd = frame.command
        t = frame.timestamp
        slots = [HistorySlot(slot=0, target_timestamp=t, timestamp=t, stand_in=False, thinned=False)]
        for j, (target, h, thinned) in enumerate(zip(admission.targets, admission.history, admission.thinned), start=1):
            slots.append(
                HistorySlot(
                    slot=j, target_timestamp=target, timestamp=t if h is None else h.timestamp, stand_in=h is None, thinned=thinned
                )
            )
        modes = {
            name: ModeWaypoints(prior_waypoints=prior[m].tolist(), final_waypoints=final[m].tolist())
            for m, name in enumerate(COMMANDS[: prior.shape[0]])
        }
        return FrameResult(
            session_id=sid,
            timestamp=t,
            command=COMMANDS[cmd],
            prior_waypoints=prior[cmd].tolist(),
            final_waypoints=final[cmd].tolist(),
            modes=modes,
            history=HistoryInfo(
                frames=slots,
                reset=admission.reset,
                reset_reason=admission.reset_reason,
                history_length=history_length,
            ),
            timing=Timing(
                decode_ms=prepared.decode_ms,
                queue_ms=out.queue_ms,
                image_ms=out.image_ms,
                bev_ms=out.bev_ms,
                head_ms=out.head_ms,
                total_ms=total_ms,
                batch_size=out.batch_size,
            ),
            model=self.model_ref,
        )


def _first_service_error(eg: BaseExceptionGroup) -> BaseException:
    """The error to report from a failed task group: the first typed one, else the first."""
    flat: list[BaseException] = []

    def walk(e: BaseException) -> None:
        if isinstance(e, BaseExceptionGroup):
            for sub in e.exceptions:
                walk(sub)
        else:
            flat.append(e)

    walk(eg)
    for e in flat:
        if isinstance(e, ServiceError):
            return e
    return flat[0]
