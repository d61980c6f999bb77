"""The serving logic behind ``/v1/plan`` and the websocket stream, framework-free.

:class:`PlanService` owns the long-lived objects of one app (manifest, engine,
session store, metrics, decode pool) and turns a list of validated frames into
:class:`service.schemas.FrameResult` s:

1. validate and decode *every* frame (decode pool, off the event loop);
2. lock the sessions involved (sorted order, per-session asyncio locks);
3. refuse out-of-order or duplicate timestamps (409) before any work;
4. per session, frame after frame in timestamp order: reset decision, history
   selection, one engine job; sessions run concurrently, so frames of different
   sessions share onnxruntime batches;
5. only when every frame succeeded, swap in the new session histories.

Any error before step 5 leaves every session exactly as it was.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from export.manifest import Manifest
from export.runtime import RuntimeOptions, load_model
from service.engine import BatchStats, Engine, FrameInput, PlanJob, PlanOutput
from service.errors import Conflict, PayloadTooLarge, ServiceError, Unavailable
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
from service.sessions import Admission, History, HistoryPolicy, SessionStore, apply_updates, check_order
from service.settings import Settings
from service.validation import InputSpec, join, prepare_frame

log = logging.getLogger("resworld.service")


class PlanService:
    """Everything one app keeps alive; built in ``lifespan``, kept on ``app.state.service``."""

    def __init__(self, settings: Settings, manifest: Manifest):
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
        )
        self.spec = InputSpec(
            cameras=tuple(manifest.cameras),
            image_hw=(int(manifest.image_height), int(manifest.image_width)),
            max_pixels=settings.max_pixels,
        )
        self.store = SessionStore(
            settings.max_sessions, settings.session_ttl_s, on_evict=lambda reason: self.metrics.evictions.labels(reason).inc()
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

    def close(self) -> None:
        if self.engine is not None:
            self.engine.stop()
        self.decode_pool.shutdown(wait=False, cancel_futures=True)

    def _on_batch(self, stats: BatchStats) -> None:
        self.metrics.observe_batch(stats.size, stats.image_s, stats.bev_s, stats.head_s)

    def readiness(self) -> ReadyStatus:
        return ReadyStatus(ready=self.status == "ready", status=self.status, detail=self.detail)

    # ------------------------------------------------------------------ info

    def model_info(self) -> ModelInfo:
        m = self.manifest
        return ModelInfo(
            name=m.model_name,
            version=m.model_version,
            hash=m.model_hash,
            trained=bool(m.trained),
            weights_source=m.weights_source,
            weights_sha256=m.weights_sha256,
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

    def session_info(self, session_id: str, digest: bool = False) -> SessionInfo | None:
        s = self.store.get(session_id)
        if s is None:
            return None
        h = s.history
        return SessionInfo(
            session_id=session_id,
            history_length=len(h.entries),
            last_timestamp=h.last_timestamp,
            cached_bytes=h.nbytes,
            frames_seen=h.frames_seen,
            resets=h.resets,
            idle_s=max(0.0, self.store.clock() - s.last_used),
            expires_in_s=self.store.expires_in(s),
            digest=h.digest() if digest else None,
        )

    # ------------------------------------------------------------------ planning

    def _prepare_all(self, frames: Sequence[tuple[str, FrameBase, str]]) -> list[tuple[FrameInput, float]]:
        # runs off the decode pool (asyncio.to_thread) and fans the cameras out to it: a pool
        # worker that waited on its own pool could deadlock once every worker did
        return [prepare_frame(frame, self.spec, field, self.decode_pool.map) for _, frame, field in frames]

    async def plan(
        self, frames: Sequence[tuple[str, FrameBase, str]], all_modes: bool, arrival: float | None = None
    ) -> list[FrameResult]:
        """Plan ``frames`` given as (session id, frame, field prefix); results in input order."""
        arrival = time.perf_counter() if arrival is None else arrival
        engine = self.engine
        if engine is None:
            raise Unavailable(f"the model is not ready ({self.status})", code="not_ready", retry_after_s=self.settings.retry_after_s)
        if len(frames) > self.settings.max_frames_per_request:
            raise PayloadTooLarge(
                f"{len(frames)} frames in one request; the limit is {self.settings.max_frames_per_request}",
                "frames",
                code="too_many_frames",
            )
        prepared = await asyncio.to_thread(self._prepare_all, frames)

        # per session, frames in timestamp order (stable: request order breaks no ties, duplicates are refused)
        order: dict[str, list[int]] = {}
        for i, (sid, _, _) in enumerate(frames):
            order.setdefault(sid, []).append(i)
        for sid, idx in order.items():
            idx.sort(key=lambda i: prepared[i][0].timestamp)
            for a, b in zip(idx, idx[1:]):
                if prepared[a][0].timestamp == prepared[b][0].timestamp:
                    raise Conflict(
                        f"two frames of session {sid!r} in this request have timestamp {prepared[b][0].timestamp!r}",
                        join(frames[b][2], "timestamp"),
                        code="duplicate_timestamp",
                    )

        outputs: dict[int, _Done] = {}
        async with self.store.acquire(order, self.settings.request_timeout_s) as sessions:
            for sid, idx in order.items():  # every ordering check before any work
                last = sessions[sid].history.last_timestamp
                for i in idx:
                    check_order(prepared[i][0].timestamp, last, frames[i][1].reset, join(frames[i][2], "timestamp"))
                    last = prepared[i][0].timestamp

            updates: dict[str, History] = {}

            async def run_session(sid: str, idx: list[int]) -> None:
                history = sessions[sid].history
                for i in idx:
                    frame_input = prepared[i][0]
                    admission = history.admit(frame_input, frames[i][1].reset, self.policy)
                    out = await engine.submit(PlanJob(frame_input, admission.history), self.settings.request_timeout_s)
                    history = history.with_frame(admission, out.cached, self.policy)
                    outputs[i] = _Done(admission, out, (time.perf_counter() - arrival) * 1e3, len(history.entries))
                updates[sid] = history

            try:
                async with asyncio.TaskGroup() as group:
                    for sid, idx in order.items():
                        group.create_task(run_session(sid, idx))
            except BaseExceptionGroup as eg:
                raise _first_service_error(eg) from None
            apply_updates(sessions, updates)

        results = []
        for i, (sid, _, _) in enumerate(frames):
            done = outputs[i]
            results.append(self._result(sid, prepared[i][0], done, prepared[i][1], all_modes))
            self.metrics.queue.observe(done.out.queue_ms / 1e3)
            self.metrics.stage.labels("decode").observe(prepared[i][1] / 1e3)
            if done.admission.reset:
                self.metrics.resets.labels(done.admission.reset_reason).inc()
        self.metrics.frames.inc(len(frames))
        return results

    def _result(
        self,
        sid: str,
        frame: FrameInput,
        done: "_Done",
        decode_ms: float,
        all_modes: bool,
    ) -> FrameResult:
        admission, out = done.admission, done.out
        prior = np.cumsum(out.prior_trajectory, axis=-2)  # per-step offsets -> waypoints, (modes, steps, 2)
        final = np.cumsum(out.final_trajectory, axis=-2)
        cmd = frame.command
        t = frame.timestamp
        slots = [HistorySlot(slot=0, target_timestamp=t, timestamp=t, stand_in=False)]
        for j, (target, h) in enumerate(zip(admission.targets, admission.history), start=1):
            slots.append(HistorySlot(slot=j, target_timestamp=target, timestamp=t if h is None else h.timestamp, stand_in=h is None))
        modes = None
        if all_modes:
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
                history_length=done.history_length,
            ),
            timing=Timing(
                decode_ms=decode_ms,
                queue_ms=out.queue_ms,
                image_ms=out.image_ms,
                bev_ms=out.bev_ms,
                head_ms=out.head_ms,
                total_ms=done.total_ms,
                batch_size=out.batch_size,
            ),
            model=self.model_ref,
        )


@dataclass(frozen=True)
class _Done:
    admission: Admission
    out: PlanOutput
    total_ms: float
    history_length: int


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
