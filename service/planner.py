"""The serving logic behind ``/v1/plan`` and the websocket stream, framework-free.

:class:`PlanService` holds the long-lived objects of one app (manifest, session
table, history-store replication, metrics, decode pool, watchers) and, once an
engine is attached, turns a list of validated frames into
:class:`service.schemas.FrameResult` s. :meth:`PlanService.plan` reads in four steps:

1. **ordering**: decode *every* frame (on the event loop for a small request, else
   on the decode pool; ``inline_decode_max_pixels``), then per
   session the frames in timestamp order; two frames of one session at one time are
   refused (409) before any work;
2. **replays**: lock the sessions (sorted order), bring each hot copy up to the
   history store's, and per frame either find it in the session's replay window (a
   re-send of a committed frame: answered as it was, runs nothing) or check that it is
   newer than everything before it (409 out of order / duplicate);
3. **run**: per session, frame after frame: reset decision, history selection, one
   engine job, a finiteness check of every output; sessions run concurrently, so
   frames of different sessions share onnxruntime batches;
4. **commit**: only when every frame succeeded, the results are built (once each),
   remembered in the replay windows, their bytes reserved in the budget (a 503
   ``memory_budget`` comes before any store write), written through to the history
   store and swapped into the session table; then watchers get them.

Any error before step 4 leaves every session exactly as it was. The whole request
runs against one deadline (``request_timeout_s`` from its arrival); each wait that
passes it answers 504 with its own code (``decode_timeout``, ``session_busy``,
``timeout``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence, TypeVar

import numpy as np

from resworld_runtime.manifest import Manifest
from service.errors import Conflict, InvalidInput, NotFound, PayloadTooLarge, ServiceError, Timeout, Unavailable
from service.limits import InflightGate
from service.metrics import Metrics
from service.replication import Source, StoreLabel, connect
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
    SessionList,
    SessionSummary,
    Timing,
)
from service.sessions import Admission, History, HistoryPolicy, Replay, SessionState, SessionStore, Stamp, check_order
from service.settings import Settings
from service.store import open_store
from service.types import BatchStats, CachedFrame, PlanJob, PlanOutput
from service.validation import CheckedCalibrations, InputSpec, Prepared, PrepareOptions, join, prepare_frame
from service.watch import WatchHub

if TYPE_CHECKING:
    from service.engine import Engine

T = TypeVar("T")
log = logging.getLogger("resworld.service")

# (session id, frame, field prefix of the frame in the request: "frames[3]", or "" on a stream)
FrameItem = tuple[str, FrameBase, str]


@dataclass(frozen=True, eq=False)
class Planned:
    """One frame that ran, before its result is built (step 3 -> step 4)."""

    index: int  # position in the request
    session_id: str
    prepared: Prepared
    admission: Admission
    output: PlanOutput
    total_ms: float  # request arrival -> this frame's output
    entries: tuple[CachedFrame, ...]  # the session's cached frames once this frame is in


class PlanService:
    """Everything one app keeps alive; built in ``lifespan``, kept on ``app.state.service``.

    Args:
        settings: the service settings.
        manifest: the served model's manifest.
        engine: a started engine; ``None`` until :meth:`attach` is called (``lifespan``
            loads the model in the background and attaches it when it is warm).
        clock: monotonic seconds for session idle times (tests step it).
    """

    def __init__(
        self,
        settings: Settings,
        manifest: Manifest,
        engine: Engine | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.settings = settings
        self.manifest = manifest
        self.metrics = Metrics(settings.max_batch_size)
        self.policy = HistoryPolicy(
            num_frames=manifest.num_frames,
            spacing_s=manifest.history_spacing_s,
            tolerance_s=settings.history_tolerance_s or manifest.history_tolerance_s,
            gap_s=settings.history_gap_s,
            jump_m=settings.pose_jump_m,
            max_speed_mps=settings.max_speed_mps,
            max_frames=settings.max_frames_per_session,
            replay_window=settings.replay_window,
        )
        self.spec = InputSpec(
            cameras=tuple(manifest.cameras),
            image_hw=(manifest.image_height, manifest.image_width),
            max_pixels=settings.max_pixels,
            can_bus_rotation=manifest.can_bus_rotation,
        )
        history_store = open_store(settings.store_url, manifest.model_hash, settings.session_ttl_s, settings.store_timeout_s)
        self.store = SessionStore(
            settings.max_sessions,
            settings.session_ttl_s,
            max_cached_bytes=settings.max_cached_bytes,
            retry_after_s=settings.retry_after_s,
            clock=clock,
            on_evict=lambda reason: self.metrics.evictions.labels(reason).inc(),
            on_drop=history_store.released,
        )
        self.replication = connect(
            history_store, self.store, self.metrics, retry_max_s=settings.store_retry_max_s, retry_after_s=settings.retry_after_s
        )
        self.gate = InflightGate(
            settings.max_inflight_requests,
            settings.max_inflight_bytes,
            retry_after_s=settings.retry_after_s,
            on_change=self._on_inflight,
            max_receiving_per_client=settings.max_receiving_per_client,
        )
        self.engine: Engine | None = None
        self.status = "loading"
        self.detail: str | None = None
        self.prepare_options = PrepareOptions(
            vectorised_checks=settings.vectorised_checks,
            fast_digest=settings.fast_digest,
            digest_while_running=settings.digest_while_running,
        )
        # a session's calibration is checked once while it stays the same (None: every frame is checked)
        self.calibrations = CheckedCalibrations(settings.calibration_cache_size) if settings.calibration_cache_size else None
        self.decode_pool = concurrent.futures.ThreadPoolExecutor(settings.decode_threads, thread_name_prefix="resworld-decode")
        self.model_ref = ModelRef(name=manifest.model_name, version=manifest.model_version, hash=manifest.model_hash)
        self.metrics.bind(
            sessions=lambda: len(self.store),
            cached_bytes=lambda: self.store.cached_bytes,
            queue_depth=lambda: self.engine.queue_depth if self.engine else 0,
        )
        self.metrics.cached_bytes_budget.set(settings.max_cached_bytes)
        self.watch = WatchHub(
            settings.max_watchers,
            settings.watch_queue_frames,
            cameras=tuple(manifest.cameras),
            bev_range=manifest.bev_range,
            retry_after_s=settings.retry_after_s,
            on_drop=self.metrics.watch_dropped.inc,
        )
        self.metrics.watchers.set_function(lambda: self.watch.count)
        if engine is not None:
            self.attach(engine)

    # ------------------------------------------------------------------ lifecycle

    def warming_up(self) -> None:
        """The model is loaded and warming up (``/readyz`` says so)."""
        self.status = "warming_up"

    def attach(self, engine: Engine) -> None:
        """Serve with ``engine`` (started and warm) from now on; ``/readyz`` turns ready."""
        self.engine = engine
        self.status, self.detail = "ready", None
        self.metrics.ready.set(1)
        m = self.manifest
        log.info("model %s %s (%s, %s) ready", m.model_name, m.model_version, m.model_hash, m.temporal_mode)

    def failed(self, exc: BaseException) -> None:
        """The model could not be loaded; ``/readyz`` answers 503 with the reason."""
        self.status, self.detail = "failed", f"{type(exc).__name__}: {exc}"

    def on_batch(self, stats: BatchStats) -> None:
        """The engine's per-batch callback (its worker thread): batch size and stage times."""
        self.metrics.observe_batch(stats.size, stats.image_s, stats.bev_s, stats.head_s)

    def close(self) -> None:
        """Stop the engine and the decode pool (blocking)."""
        if self.engine is not None:
            self.engine.stop()
        self.decode_pool.shutdown(wait=False, cancel_futures=True)

    async def aclose(self) -> None:
        await self.replication.close()

    def _on_inflight(self, requests: int, nbytes: int) -> None:
        self.metrics.inflight_requests.set(requests)
        self.metrics.inflight_bytes.set(nbytes)

    def readiness(self) -> ReadyStatus:
        detail = self.detail
        degraded = self.replication.degraded()
        if self.status == "ready" and degraded is not None:
            # still ready: every replica keeps serving from its hot copies while the store is away
            detail = f"degraded: {degraded}; serving from memory"
        return ReadyStatus(ready=self.status == "ready", status=self.status, detail=detail)

    async def resync(self) -> int:
        """Write back the sessions committed while the store was down (the sweeper calls this)."""
        return await self.replication.resync()

    # ------------------------------------------------------------------ info

    def model_info(self) -> ModelInfo:
        m = self.manifest
        return ModelInfo(
            name=m.model_name,
            version=m.model_version,
            hash=m.model_hash,
            trained=m.trained,
            weights_source=m.weights_source,
            state_dict_sha256=m.state_dict_sha256,
            weights_file_sha256=m.weights_file_sha256,
            temporal_mode=m.temporal_mode,
            num_frames=m.num_frames,
            history_spacing_s=m.history_spacing_s,
            history_tolerance_s=self.policy.tolerance_s,
            step_s=m.step_s,
            waypoint_times_s=m.waypoint_times_s,
            cameras=list(m.cameras),
            image_height=m.image_height,
            image_width=m.image_width,
            opset=m.opset,
            deform_op=m.deform_op,
            precision=dict(m.precision),
            conventions=dict(m.conventions),
            parity=dict(m.parity),
            versions=dict(m.versions),
        )

    async def list_sessions(self) -> SessionList:
        """The live sessions: this replica's hot copies, and with a shared store every other replica's too."""
        out, limit = [], self.settings.max_listed_sessions
        for sid in self.store.ids():
            state = self.store.get(sid)  # an expired idle session is evicted on the way
            if state is not None:
                h = state.history
                out.append(
                    SessionSummary(
                        session_id=sid, last_timestamp=h.last_timestamp, history_length=len(h.entries), watchers=self.watch.watchers(sid)
                    )
                )
        listed = await self.replication.listed(limit)
        if listed is None:
            return SessionList(sessions=out[:limit], truncated=len(out) > limit)
        stored, more = listed
        here = {s.session_id for s in out}
        out += [
            SessionSummary(session_id=s.session_id, last_timestamp=s.last_timestamp, history_length=s.history_length,
                           watchers=self.watch.watchers(s.session_id), held_here=False)
            for s in stored if s.session_id not in here
        ]  # fmt: skip
        return SessionList(sessions=out[:limit], scope="fleet", truncated=more or len(out) > limit)

    async def session_info(self, session_id: str, digest: bool = False) -> SessionInfo | None:
        """A session as this replica holds it, else as the shared store holds it (any replica answers)."""
        s = self.store.get(session_id)
        stored = await self.replication.newer(session_id, s)
        if stored is not None:
            h, version, idle, expires, source = stored.history, stored.stamp.version, None, None, "store"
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
        """Drop a session in the store and here (any replica may be asked); returns the bytes freed here.

        The store's half comes first, under the session's lock: when the store cannot be
        reached the DELETE is a 503 ``store_unavailable`` and the hot copy stays as it was.
        """
        if self.store.get(session_id) is None:
            if not await self.replication.delete(session_id, None):
                raise NotFound(f"no session {session_id!r}", "session_id", code="session_not_found")
            return 0

        async def store_half(s: SessionState) -> None:
            await self.replication.delete(session_id, None if s.stamp is None else s.stamp.lineage)

        return await self.store.delete(session_id, self.settings.request_timeout_s, first=store_half)

    # ------------------------------------------------------------------ planning

    def deadline_for(self, arrival: float) -> float:
        """The one deadline of a request that arrived at ``arrival`` (``time.perf_counter``)."""
        return arrival + self.settings.request_timeout_s

    @staticmethod
    def remaining(deadline: float) -> float:
        """Seconds left before ``deadline``; 504 ``timeout`` when there are none."""
        left = deadline - time.perf_counter()
        if left <= 0:
            raise Timeout("the request deadline (request_timeout_s) passed before it could finish")
        return left

    async def plan(
        self,
        frames: Sequence[FrameItem],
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
        prepared = await self._decode(frames, deadline)
        order = self._ordering(frames, prepared)
        async with self.store.acquire(order, self.remaining(deadline)) as sessions:
            sources = {sid: await self.replication.sync(sessions[sid]) for sid in order}
            replays = self._replays(frames, prepared, order, sessions)
            planned, updates = await self._run(engine, frames, prepared, order, sessions, replays, arrival, deadline)
            results = await self._commit(planned, updates, sessions, sources)
        return self._replies(frames, results, replays, sources, sessions, all_modes)

    async def _decode(self, frames: Sequence[FrameItem], deadline: float) -> list[Prepared]:
        """Validate and decode every frame; 504 ``decode_timeout`` when that outlives the deadline.

        A request of at most ``inline_decode_max_pixels`` is prepared right here on the
        event loop, cameras one after the other: for tiny frames the two thread hops
        there and back and the fan-out to the pool cost more than the decoding itself
        (``resworld bench overhead``). Larger requests go to the decode pool, cameras in
        parallel, and that wait is bounded by the deadline.
        """
        h, w = self.spec.image_hw
        if len(frames) * len(self.spec.cameras) * h * w <= self.settings.inline_decode_max_pixels:
            self.remaining(deadline)
            cameras = self._inline_map if self._decode_helpers_pay(frames) else map
            prepared = [
                prepare_frame(frame, self.spec, field, cameras, self.prepare_options, self.calibrations) for _, frame, field in frames
            ]
            if deadline - time.perf_counter() <= 0:
                raise Timeout(
                    "decoding the request's images outlived the request deadline (request_timeout_s)", code="decode_timeout"
                )
            return prepared
        try:
            return await asyncio.wait_for(asyncio.to_thread(self._prepare_all, frames), self.remaining(deadline))
        except TimeoutError:
            raise Timeout(
                "decoding the request's images outlived the request deadline (request_timeout_s)", code="decode_timeout"
            ) from None

    def _decode_helpers_pay(self, frames: Sequence[FrameItem]) -> bool:
        """Whether pool workers should help the loop decode ``frames`` inline: only with cores to spare (this the one
        request in flight and the engine idle: under load a helper's wake-ups cost throughput, and frames decoded
        sooner one by one make smaller batches) and encoded images to decode (raw pixels are a copy)."""
        if self.settings.inline_decode_threads < 2 or self.engine is None or not self.engine.idle or self.gate.requests > 1:
            return False
        return any(cam.image is not None for _, frame, _ in frames for cam in frame.cameras.values())

    def _inline_map(self, fn: Callable[[str], T], names: Iterable[str]) -> list[T]:
        """``map(fn, names)`` on this thread with ``inline_decode_threads - 1`` decode-pool workers helping.

        Every thread takes the next camera not yet taken until none is left; JPEG decoding
        lets go of the GIL, so on an idle machine the cameras decode side by side. Waits
        only for a helper that has begun (at most its last camera): one still queued
        behind other work is withdrawn. The first error in camera order is raised.
        """
        items = list(names)
        results: list[Any] = [None] * len(items)
        errors: list[BaseException | None] = [None] * len(items)
        left = iter(range(len(items)))  # shared: each index is taken by one thread

        def drain() -> None:
            for k in left:
                try:
                    results[k] = fn(items[k])
                except BaseException as exc:  # re-raised below, in camera order
                    errors[k] = exc

        helpers = [self.decode_pool.submit(drain) for _ in range(self.settings.inline_decode_threads - 1)]
        drain()
        for helper in helpers:
            if not helper.cancel():
                helper.result()
        for error in errors:
            if error is not None:
                raise error
        return results

    def _prepare_all(self, frames: Sequence[FrameItem]) -> list[Prepared]:
        # runs off the decode pool (asyncio.to_thread) and fans the cameras out to it: a pool
        # worker that waited on its own pool could deadlock once every worker did
        return [
            prepare_frame(frame, self.spec, field, self.decode_pool.map, self.prepare_options, self.calibrations)
            for _, frame, field in frames
        ]

    @staticmethod
    def _ordering(frames: Sequence[FrameItem], prepared: Sequence[Prepared]) -> dict[str, list[int]]:
        """Per session, its frames' indices in timestamp order; 409 for two of one session at one time."""
        order: dict[str, list[int]] = {}
        for i, (sid, _, _) in enumerate(frames):
            order.setdefault(sid, []).append(i)
        for sid, idx in order.items():
            idx.sort(key=lambda i: prepared[i].frame.timestamp)  # stable: duplicates are refused below
            for a, b in zip(idx, idx[1:]):
                if prepared[a].frame.timestamp == prepared[b].frame.timestamp:
                    raise Conflict(
                        f"two frames of session {sid!r} in this request have timestamp {prepared[b].frame.timestamp!r}",
                        join(frames[b][2], "timestamp"),
                        code="duplicate_timestamp",
                    )
        return order

    @staticmethod
    def _replays(
        frames: Sequence[FrameItem], prepared: Sequence[Prepared], order: dict[str, list[int]], sessions: dict[str, SessionState]
    ) -> dict[int, Replay]:
        """The frames that re-send committed ones; every other frame must be newer than the one before (409)."""
        replays: dict[int, Replay] = {}
        for sid, idx in order.items():  # every check before any work
            history = sessions[sid].history
            last = history.last_timestamp
            for i in idx:
                timestamp = prepared[i].frame.timestamp
                replay = history.replay_of(timestamp, lambda: prepared[i].digest)
                if replay is not None:
                    replays[i] = replay
                    continue
                check_order(timestamp, last, frames[i][1].reset, join(frames[i][2], "timestamp"))
                last = timestamp
        return replays

    async def _run(
        self,
        engine: Engine,
        frames: Sequence[FrameItem],
        prepared: Sequence[Prepared],
        order: dict[str, list[int]],
        sessions: dict[str, SessionState],
        replays: dict[int, Replay],
        arrival: float,
        deadline: float,
    ) -> tuple[dict[str, list[Planned]], dict[str, History]]:
        """Run every new frame; per session its planned frames and its next history (no replays yet)."""
        planned: dict[str, list[Planned]] = {}
        updates: dict[str, History] = {}

        async def run_session(sid: str, idx: list[int]) -> None:
            history = sessions[sid].history
            done: list[Planned] = []
            for i in idx:
                if i in replays:
                    continue
                p, reset, field = prepared[i], frames[i][1].reset, frames[i][2]
                admission = history.admit(p.frame, reset, self.policy)
                job = PlanJob(p.frame, admission.history, want_heatmap=self.watch.watching(sid))
                # the digest (needed only to commit, for a frame not checked as a re-send) while the engine runs
                out = await engine.submit(job, self.remaining(deadline), while_queued=lambda: p.digest)
                problem = out.non_finite()
                if problem is not None:
                    raise InvalidInput(
                        f"the model's {problem} is not finite for this frame (check its calibration, pose and "
                        "ego_status); nothing was committed",
                        field or None,
                        code="non_finite_output",
                    )
                history = history.with_frame(admission, out.cached, self.policy)
                done.append(Planned(i, sid, p, admission, out, (time.perf_counter() - arrival) * 1e3, history.entries))
            if done:  # a session of replays only commits nothing
                planned[sid], updates[sid] = done, history

        if len(order) == 1:  # one session (every stream message): no task to start and join
            ((sid, idx),) = order.items()
            await run_session(sid, idx)
            return planned, updates
        try:
            async with asyncio.TaskGroup() as group:
                for sid, idx in order.items():
                    group.create_task(run_session(sid, idx))
        except BaseExceptionGroup as eg:
            raise _first_service_error(eg) from None
        return planned, updates

    async def _commit(
        self,
        planned: dict[str, list[Planned]],
        updates: dict[str, History],
        sessions: dict[str, SessionState],
        sources: dict[str, Source],
    ) -> dict[int, FrameResult]:
        """Build each new frame's result, remember it for re-sends, write through, swap the histories in."""
        expected = self.replication.expected_label()
        results: dict[int, FrameResult] = {}
        for sid, done in planned.items():
            for p in done:
                results[p.index] = self._result(p, sources[sid], expected)
            # a reset drops the replay window: only the frames from the last reset on are remembered
            first = max((k for k, p in enumerate(done) if p.admission.reset), default=0)
            history = updates[sid]
            for p in done[first:]:
                history = history.with_replay(Replay(p.prepared.frame.timestamp, p.prepared.digest, results[p.index]), self.policy)
            updates[sid] = history
        # the room is held before anything is written (503 memory_budget here, never after a durable write)
        with self.store.reserve(sessions, updates):
            stamps: dict[str, Stamp] = {}
            for sid, history in updates.items():  # write-through, before the reply
                stamps[sid], label = await self.replication.write(sessions[sid], history)
                if label != expected:  # the write found the store down: say so (the replay window keeps the first answer)
                    for p in planned[sid]:
                        results[p.index] = _relabel(results[p.index], sources[sid], label)
            self.store.commit(sessions, updates, stamps, reserved=True)
        # never waits: a slow watcher drops its oldest frames
        self.watch.publish(
            [
                (sid, self.watch.capture(results[p.index], p.prepared.frame, p.admission.history, p.entries, p.output.heatmap))
                for sid, done in planned.items()
                if self.watch.watching(sid)
                for p in done
            ]
        )
        return results

    def _replies(
        self,
        frames: Sequence[FrameItem],
        results: dict[int, FrameResult],
        replays: dict[int, Replay],
        sources: dict[str, Source],
        sessions: dict[str, SessionState],
        all_modes: bool,
    ) -> list[FrameResult]:
        """The results in request order (replays as first sent, marked), counted in the metrics."""
        replies = []
        for i, (sid, _, _) in enumerate(frames):
            if i in replays:
                self.metrics.replays.inc()
                result = _relabel(replays[i].result, sources[sid], self.replication.label(sessions[sid]), replay=True)
            else:
                result = results[i]
                self.metrics.queue.observe(result.timing.queue_ms / 1e3)
                self.metrics.stage.labels("decode").observe(result.timing.decode_ms / 1e3)
                if result.history.reset:
                    self.metrics.resets.labels(result.history.reset_reason).inc()
                self.metrics.frames.inc()
            # the replay window keeps every mode (a re-send may ask for them); this reply shows them on request
            replies.append(result if all_modes else result.model_copy(update={"modes": None}))
        return replies

    def _result(self, p: Planned, source: Source, store: StoreLabel) -> FrameResult:
        """The reply for one planned frame, with every mode."""
        frame, admission, out = p.prepared.frame, p.admission, p.output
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
            session_id=p.session_id,
            timestamp=t,
            command=COMMANDS[cmd],
            prior_waypoints=prior[cmd].tolist(),
            final_waypoints=final[cmd].tolist(),
            modes=modes,
            history=HistoryInfo(
                frames=slots,
                reset=admission.reset,
                reset_reason=admission.reset_reason,
                history_length=len(p.entries),
                source=source,
                store=store,
            ),
            timing=Timing(
                decode_ms=p.prepared.decode_ms,
                queue_ms=out.queue_ms,
                image_ms=out.image_ms,
                bev_ms=out.bev_ms,
                head_ms=out.head_ms,
                total_ms=p.total_ms,
                batch_size=out.batch_size,
            ),
            model=self.model_ref,
        )


def _relabel(result: FrameResult, source: Source, store: StoreLabel, replay: bool = False) -> FrameResult:
    """``result`` with this request's ``history.source`` and ``history.store`` (and ``replay``)."""
    history = result.history.model_copy(update={"source": source, "store": store})
    return result.model_copy(update={"history": history, "replay": replay or result.replay})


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
