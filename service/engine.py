"""The inference engine: the three ONNX stages, per-frame caching units, batching.

No web framework here. The engine takes :class:`PlanJob` s (one new frame plus the
cached history frames chosen for it), gathers jobs of different sessions into one
onnxruntime batch on a worker thread, and hands back :class:`PlanOutput` s (the
trajectories plus the new frame's cacheable stage output).

Stage I/O follows ``docs/architecture.md``; what differs between the two temporal
modes lives in one small strategy each (:class:`WarpMode`, :class:`ProjectMode`):

* ``warp``: image and bev stage for the new frame only (``cam_to_target = cam_to_ego``);
  the head gets the T BEVs with ``frame_to_current = inv(E_t) @ E_f``. Cache: ``bev``.
* ``project``: image stage for the new frame only; bev stage for all T frames in
  one batched call with ``cam_to_target = inv(E_t) @ E_f @ cam_to_ego_f``. Cache:
  ``frustum`` with the frame's calibration.

A history slot with no suitable frame (``None``) is filled by the current frame,
as the released code does at a scene start.

The value types (:class:`FrameInput`, :class:`CachedFrame`, :class:`PlanJob`,
:class:`PlanOutput`) live in :mod:`service.types`, importable without onnxruntime;
they are re-exported here for the callers that drive the engine directly.

The glue between the stages (take a batch item, stack histories, check finiteness)
goes through ``resworld_runtime.device``: numpy by default, and with IO binding the same
operations on the model's device, where the cached features then stay.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from resworld_runtime.device import Array, DeviceArrays, HostArrays, array_shape, arrays_for, to_host
from resworld_runtime.loader import ModelRuntime
from resworld.geometry import can_bus_matrix, can_bus_row, cameras_to_current, relative_pose
from service.errors import InternalError, Timeout, Unavailable
from service.types import BatchStats, CachedFrame, FrameInput, PlanJob, PlanOutput

log = logging.getLogger("resworld.service.engine")



@dataclass
class _Pending:
    job: PlanJob
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)


_STOP = object()


@dataclass(frozen=True, eq=False)
class NewFrames:
    """The new frames of one batch, stacked, and their image-stage output."""

    frames: list[FrameInput]
    intrinsics: np.ndarray  # (B, N, 3, 3)
    cam_to_ego: np.ndarray  # (B, N, 4, 4)
    post_rot: np.ndarray  # (B, N, 3, 3)
    post_tran: np.ndarray  # (B, N, 3)
    frustum: Array  # (B, N, C, D, Wf)


RunGraph = Callable[..., dict[str, Array]]
Arrays = HostArrays | DeviceArrays


class WarpMode:
    """``warp``: a frame's BEV is computed once, in its own ego frame, and cached; the head
    warps the history BEVs into the current frame (its ``frame_to_current`` input)."""

    name = "warp"

    def head_bev(self, run: RunGraph, ops: Arrays, jobs: Sequence[PlanJob], new: NewFrames) -> tuple[Array, Array, list[Array]]:
        """(the head's BEV input (B, T, E, Hb, Wb), the batch of new features (B, ...), each job's own)."""
        bev = run(
            "bev_stage",
            frustum=new.frustum,
            intrinsics=new.intrinsics,
            cam_to_target=new.cam_to_ego,
            post_rot=new.post_rot,
            post_tran=new.post_tran,
        )["bev"]  # (B, E, Hb, Wb)
        own = [ops.take(bev, b) for b in range(len(jobs))]
        slots = [x for b, job in enumerate(jobs) for x in [own[b]] + [h.features if h else own[b] for h in job.history]]
        return ops.stack(slots, (len(jobs), len(jobs[0].history) + 1)), bev, own

    def cached(self, frame: FrameInput, features: Array) -> CachedFrame:
        return CachedFrame(frame.timestamp, frame.ego_to_global, frame.can_bus_row, features)


class ProjectMode:
    """``project`` (the released code's behaviour): a frame's frustum features are cached
    with its calibration; every plan projects all T frames into the current ego frame."""

    name = "project"

    def head_bev(self, run: RunGraph, ops: Arrays, jobs: Sequence[PlanJob], new: NewFrames) -> tuple[Array, Array, list[Array]]:
        # slot 0 and every stand-in use the new frame; the rest their cached frustum + calibration
        own = [ops.take(new.frustum, b) for b in range(len(jobs))]
        fr, intr, c2t, prot, ptran = [], [], [], [], []
        for b, job in enumerate(jobs):
            e_t = job.frame.ego_to_global
            for h in [None, *job.history]:
                fr.append(own[b] if h is None else h.features)
                intr.append(new.intrinsics[b] if h is None else h.intrinsics)
                prot.append(new.post_rot[b] if h is None else h.post_rot)
                ptran.append(new.post_tran[b] if h is None else h.post_tran)
                e_f, cams = (e_t, new.cam_to_ego[b]) if h is None else (h.ego_to_global, h.cam_to_ego)
                c2t.append(cameras_to_current(e_t, e_f, cams))  # (N, 4, 4) float64
        bev = run(
            "bev_stage",
            frustum=ops.stack(fr, (len(fr),)),
            intrinsics=np.stack(intr),
            cam_to_target=np.stack(c2t),
            post_rot=np.stack(prot),
            post_tran=np.stack(ptran),
        )["bev"]  # (B * T, E, Hb, Wb)
        return ops.reshape(bev, (len(jobs), len(fr) // len(jobs), *array_shape(bev)[1:])), new.frustum, own

    def cached(self, frame: FrameInput, features: Array) -> CachedFrame:
        return CachedFrame(
            frame.timestamp,
            frame.ego_to_global,
            frame.can_bus_row,
            features,
            intrinsics=frame.intrinsics,
            cam_to_ego=frame.cam_to_ego,
            post_rot=frame.post_rot,
            post_tran=frame.post_tran,
        )


TEMPORAL_MODES: dict[str, WarpMode | ProjectMode] = {"warp": WarpMode(), "project": ProjectMode()}


class Engine:
    """The stages of one exported model plus a batching worker thread.

    Args:
        runtime: the loaded model (``resworld_runtime.loader.load_model``).
        max_batch_size: most frames in one onnxruntime call.
        max_queue_delay_s: how long the first frame of a batch waits for more.
        max_queue_size: frames that may wait; :meth:`submit` refuses more (503).
        retry_after_s: the Retry-After a refused frame is told.
        on_batch: called on the worker thread after every batch (metrics).
    """

    def __init__(
        self,
        runtime: ModelRuntime,
        max_batch_size: int = 8,
        max_queue_delay_s: float = 0.0,
        max_queue_size: int = 64,
        retry_after_s: int = 1,
        on_batch: Callable[[BatchStats], None] | None = None,
    ):
        assert max_batch_size >= 1, "max_batch_size must be >= 1"
        self.runtime = runtime
        self.manifest = runtime.manifest
        self.temporal_mode = self.manifest.temporal_mode
        assert self.temporal_mode in TEMPORAL_MODES, f"unknown temporal mode {self.temporal_mode!r}"
        self.mode = TEMPORAL_MODES[self.temporal_mode]
        self.num_frames = self.manifest.num_frames
        self.max_batch_size = max_batch_size
        self.max_queue_delay_s = max_queue_delay_s
        self.retry_after_s = retry_after_s
        self.on_batch = on_batch
        self._dtypes = {
            name: {t.name: np.dtype(t.dtype) for t in graph.inputs} for name, graph in self.manifest.graphs.items()
        }
        self._head_warps = "frame_to_current" in runtime.input_names("head")
        # numpy glue, or with IO binding the same glue on the device (cached features stay there)
        self.arrays = arrays_for(runtime.options)
        self._wrap_yaw = self.manifest.can_bus_wrap_yaw
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue_size)
        self._thread: threading.Thread | None = None
        self._running = False  # the worker thread runs a batch now; read by idle

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="resworld-engine", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._thread is not None:
            self._queue.put(_STOP)  # blocks only while the queue is full, which a stopping server drains
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def queue_depth(self) -> int:
        return self._queue.qsize()

    @property
    def idle(self) -> bool:
        """No batch running and none waiting: the cores onnxruntime uses are free (a hint; it may change at once)."""
        return not self._running and self._queue.empty()

    # ------------------------------------------------------------------ submission

    async def submit(self, job: PlanJob, timeout_s: float, while_queued: Callable[[], object] | None = None) -> PlanOutput:
        """Queue one job and wait for its batch; 503 when the queue is full.

        ``while_queued`` runs on the caller's thread once the job is queued, while the
        engine thread runs it: work the result does not depend on, off its critical path.
        """
        assert self._thread is not None, "engine not started"
        pending = _Pending(job)
        job.enqueued = time.perf_counter()
        try:
            self._queue.put_nowait(pending)
        except queue.Full:
            raise Unavailable(
                f"the engine queue is full ({self._queue.maxsize} frames waiting); retry later",
                code="queue_full",
                retry_after_s=self.retry_after_s,
            ) from None
        result = asyncio.wrap_future(pending.future)
        if while_queued is not None:
            try:
                while_queued()
            except BaseException:
                pending.future.cancel()  # a batch not yet started skips it; a running one answers nobody
                raise
        try:
            async with asyncio.timeout(timeout_s):  # wakes this task straight from the result (wait_for adds a hop)
                return await result
        except TimeoutError:
            pending.future.cancel()
            raise Timeout(f"no result within {timeout_s:g} s") from None

    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is _STOP:
                return
            batch = [first]
            deadline = first.job.enqueued + self.max_queue_delay_s
            stop = False
            while len(batch) < self.max_batch_size:
                remaining = deadline - time.perf_counter()
                try:
                    item = self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is _STOP:
                    stop = True
                    break
                batch.append(item)
            live = [p for p in batch if p.future.set_running_or_notify_cancel()]
            if live:
                self._running = True
                try:
                    self._serve(live)
                finally:
                    self._running = False
            if stop:
                return

    def _serve(self, live: list[_Pending]) -> None:
        """Run one batch and answer its waiters.

        onnxruntime's errors are untyped and say nothing of which frame caused them, so a
        failed batch of several jobs runs again job by job: only the job that fails on its
        own gets the 500, the others get their plans (each then exactly a lone run's).
        """
        try:
            outputs = self.run_batch([p.job for p in live])
        except Exception:
            log.exception("batch of %d failed%s", len(live), "; running its jobs one by one" if len(live) > 1 else "")
            if len(live) == 1:
                live[0].future.set_exception(InternalError("inference failed; see the server log"))
                return
            for p in live:
                self._serve([p])
            return
        for p, out in zip(live, outputs):
            p.future.set_result(out)

    # ------------------------------------------------------------------ the stages

    def _run(self, graph: str, **feeds: Array) -> dict[str, Array]:
        dtypes = self._dtypes[graph]
        cast = {
            k: v if not isinstance(v, np.ndarray) else np.ascontiguousarray(v, dtype=dtypes.get(k, v.dtype))
            for k, v in feeds.items()
            if k in dtypes
        }
        if self.arrays.on_device:
            return self.runtime.run_values(graph, **cast)
        return self.runtime.run(graph, **cast)

    def run_batch(self, jobs: Sequence[PlanJob]) -> list[PlanOutput]:
        """Run one batch synchronously (the worker thread, warm-up and tests call this)."""
        assert jobs, "empty batch"
        for job in jobs:
            assert len(job.history) == self.num_frames - 1, "history must have T - 1 slots"
        start = time.perf_counter()
        frames = [j.frame for j in jobs]
        intrinsics = np.stack([f.intrinsics for f in frames])
        cam_to_ego = np.stack([f.cam_to_ego for f in frames])
        post_rot = np.stack([f.post_rot for f in frames])
        post_tran = np.stack([f.post_tran for f in frames])
        frustum = self._run(
            "image_stage",
            images=np.stack([f.images for f in frames]),
            intrinsics=intrinsics,
            cam_to_ego=cam_to_ego,
            post_rot=post_rot,
            post_tran=post_tran,
        )["frustum"]  # (B, N, C, D, Wf)
        t_image = time.perf_counter()

        new = NewFrames(frames, intrinsics, cam_to_ego, post_rot, post_tran, frustum)
        bev, new_features, own = self.mode.head_bev(self._run, self.arrays, jobs, new)  # (B, T, E, Hb, Wb), (B, ...), B x (...)
        # (B,) bool on the device; numpy features are checked once, by PlanOutput.non_finite()
        finite = self.arrays.finite_rows(new_features) if self.arrays.on_device else None
        poses = [[j.frame.ego_to_global] + [h.ego_to_global if h else j.frame.ego_to_global for h in j.history] for j in jobs]
        t_bev = time.perf_counter()

        can_bus = np.stack(
            [
                can_bus_matrix(
                    np.stack([j.frame.can_bus_row] + [h.can_bus_row if h else j.frame.can_bus_row for h in j.history]),
                    wrap_yaw=self._wrap_yaw,
                )
                for j in jobs
            ]
        )  # (B, T, 18)
        feeds = {"bev": bev, "can_bus": can_bus, "command": np.array([f.command for f in frames], dtype=np.int64)}
        if self._head_warps:
            feeds["frame_to_current"] = np.stack([relative_pose(p[0], np.stack(p)) for p in poses])  # (B, T, 4, 4)
        head = {name: to_host(v) for name, v in self._run("head", **feeds).items()}
        t_head = time.perf_counter()
        watched = to_host(bev) if any(j.want_heatmap for j in jobs) else None

        stats = BatchStats(len(jobs), t_image - start, t_bev - t_image, t_head - t_bev)
        if self.on_batch is not None:
            self.on_batch(stats)
        outputs = []
        for b, job in enumerate(jobs):
            cached = self.mode.cached(job.frame, own[b])
            outputs.append(
                PlanOutput(
                    prior_trajectory=np.asarray(head["prior_trajectory"][b], dtype=np.float64),
                    final_trajectory=np.asarray(head["final_trajectory"][b], dtype=np.float64),
                    cached=cached,
                    queue_ms=max(0.0, (start - job.enqueued) * 1e3) if job.enqueued else 0.0,
                    image_ms=stats.image_s * 1e3,
                    bev_ms=stats.bev_s * 1e3,
                    head_ms=stats.head_s * 1e3,
                    batch_size=len(jobs),
                    heatmap=np.sqrt(np.square(watched[b, 0], dtype=np.float32).sum(axis=0)) if job.want_heatmap else None,
                    features_finite=None if finite is None else bool(finite[b]),
                )
            )
        return outputs

    # ------------------------------------------------------------------ warm-up

    def dummy_frame(self, timestamp: float = 0.0) -> FrameInput:
        """A plausible all-black frame (identity rig, pinhole intrinsics) for warm-up."""
        m = self.manifest
        n, h, w = len(m.cameras), m.image_height, m.image_width
        k = np.array([[w, 0.0, w / 2], [0.0, w, h / 2], [0.0, 0.0, 1.0]])
        pose = np.eye(4)
        return FrameInput(
            timestamp=timestamp,
            command=2,
            images=np.zeros((n, h, w, 3), np.uint8),
            intrinsics=np.repeat(k[None], n, 0),
            cam_to_ego=np.repeat(np.eye(4)[None], n, 0),
            post_rot=np.repeat(np.eye(3)[None], n, 0),
            post_tran=np.zeros((n, 3)),
            ego_to_global=pose,
            can_bus_row=can_bus_row(pose, rotation=m.can_bus_rotation),
        )

    def warm_up(self, batch_sizes: Sequence[int] = (1,)) -> None:
        """Run dummy batches so that the first real request does not pay for allocation."""
        frame = self.dummy_frame()
        for size in sorted(set(batch_sizes)):
            self.run_batch([PlanJob(frame, [None] * (self.num_frames - 1)) for _ in range(size)])


# the value types are re-exported for the callers that drive the engine directly (benchmarks, tests)
__all__ = ["BatchStats", "CachedFrame", "Engine", "FrameInput", "PlanJob", "PlanOutput", "ProjectMode", "TEMPORAL_MODES", "WarpMode"]
