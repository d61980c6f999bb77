"""Read-only watching of a session: every committed frame pushed to its watchers.

The planner publishes each committed frame of a watched session to a
:class:`WatchHub` (``WS /v1/sessions/{id}/watch``, the viewer page). Publishing
never waits and never fails the plan: it appends a :class:`WatchFrame` (the raw
material, nothing encoded yet) to each watcher's bounded queue, and a watcher that
falls behind loses its *oldest* frames, counted, instead of slowing the session.
The message a watcher receives (JSON: the frame's result with all modes, the
history frames' ego positions in the planning frame, a BEV feature heatmap, camera
thumbnails; ``docs/api.md``, "Watching a session") is built once per frame, on a
worker thread, by the first watcher that sends it, and shared by the others.

No web framework here; the websocket route is in :mod:`service.routes.stream`.
"""

from __future__ import annotations

import asyncio
import base64
import collections
import json
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import simplejpeg

from resworld.geometry import relative_pose
from service.errors import Unavailable

HEATMAP_MAX_CELLS = 64  # per side: the heatmap a watcher gets is at most 64 x 64
THUMBNAIL_MAX_WIDTH = 176  # px: tiny (256 wide) is halved, official (704) quartered
THUMBNAIL_QUALITY = 70


# --------------------------------------------------------------------------- message parts


def planning_xy(current_ego_to_global: np.ndarray, frame_ego_to_global: np.ndarray) -> list[float]:
    """Where a frame's ego origin lies in the current planning frame: [x right, y forward], metres.

    The ego frame is x forward, y left (``docs/conventions.md``); the planning frame
    is x right, y forward, so (x, y)_planning = (-y, x)_ego.
    """
    t = relative_pose(current_ego_to_global, frame_ego_to_global)[:3, 3]
    return [float(-t[1]), float(t[0])]


def block_mean(values: np.ndarray, max_cells: int) -> np.ndarray:
    """Average ``values`` (H, W) over blocks so that neither side exceeds ``max_cells``.

    Blocks are ``ceil(side / max_cells)`` cells; the last block of a side may be
    shorter and is averaged over what it holds, so the extent is unchanged.
    """
    out = np.asarray(values, dtype=np.float64)
    for axis in (0, 1):
        n = out.shape[axis]
        step = math.ceil(n / max_cells)
        if step > 1:
            starts = np.arange(0, n, step)
            counts = np.diff(np.append(starts, n))
            out = np.add.reduceat(out, starts, axis=axis) / np.expand_dims(counts, 1 - axis)
    return out


def heatmap_payload(norm: np.ndarray, x_range: Sequence[float], y_range: Sequence[float], max_cells: int = HEATMAP_MAX_CELLS) -> dict[str, Any]:
    """The heatmap a watcher gets, drawn forward-up, from the per-cell L2 norm of a BEV (Hb, Wb).

    The BEV grid's rows follow ego y (left) over ``y_range`` and its columns ego x
    (forward) over ``x_range`` (``docs/model.md``). The payload is re-laid out for a
    top-down drawing of the planning frame: row 0 is the forward-most band, column 0
    the left-most, so planning x spans ``extent_m.x`` left to right and planning y
    ``extent_m.y`` bottom to top. Values are min-max normalised to 0..255 (``min``,
    ``max``: the norms those stand for).
    """
    assert norm.ndim == 2, f"heatmap must be (Hb, Wb), got {norm.shape}"
    cells = block_mean(norm, max_cells)
    # (ego y rows, ego x cols) -> (forward-first rows, left-first cols): transpose, then flip both
    view = cells.T[::-1, ::-1]
    lo, hi = float(view.min()), float(view.max())
    scaled = np.zeros(view.shape, np.uint8) if hi <= lo else np.round((view - lo) * (255.0 / (hi - lo))).astype(np.uint8)
    return {
        "shape": [int(scaled.shape[0]), int(scaled.shape[1])],
        "data": base64.b64encode(np.ascontiguousarray(scaled).tobytes()).decode(),
        "min": lo,
        "max": hi,
        "extent_m": {"x": [-float(y_range[1]), -float(y_range[0])], "y": [float(x_range[0]), float(x_range[1])]},
    }


def thumbnail(image: np.ndarray, max_width: int = THUMBNAIL_MAX_WIDTH, quality: int = THUMBNAIL_QUALITY) -> dict[str, Any]:
    """One camera image (H, W, 3) uint8, block-averaged by an integer factor to at most ``max_width``, as JPEG."""
    h, w = image.shape[:2]
    f = max(1, math.ceil(w / max_width))
    small = image[: h - h % f, : w - w % f].reshape(h // f, f, w // f, f, 3).mean(axis=(1, 3))
    pixels = np.ascontiguousarray(np.round(small).astype(np.uint8))
    jpeg = simplejpeg.encode_jpeg(pixels, quality=quality, colorspace="RGB")
    return {"width": int(pixels.shape[1]), "height": int(pixels.shape[0]), "jpeg": base64.b64encode(jpeg).decode()}


# --------------------------------------------------------------------------- one published frame


@dataclass(eq=False)
class WatchFrame:
    """What the planner hands over for one committed frame; the message is built later, once.

    Args:
        result: the frame's ``FrameResult`` with ``modes`` filled.
        cameras: camera names, rig (manifest) order.
        images: (N, H, W, 3) uint8, the decoded frame in that order.
        ego_to_global: (4, 4) the frame's pose.
        slots: per history slot 1 .. T-1, the cached frame's pose (``None``: the current frame stood in).
        cached: every frame the session keeps after this one, oldest first: (timestamp, pose).
        heatmap: per-cell L2 norm of the BEV the head saw (Hb, Wb), or ``None``.
        bev_range: (x_range, y_range) of the BEV grid, ego frame, metres.
    """

    result: Any
    cameras: Sequence[str]
    images: np.ndarray
    ego_to_global: np.ndarray
    slots: Sequence[np.ndarray | None]
    cached: Sequence[tuple[float, np.ndarray]]
    heatmap: np.ndarray | None
    bev_range: tuple[Sequence[float], Sequence[float]]
    _built: asyncio.Future | None = field(default=None, repr=False)

    def build(self) -> str:
        """The watch message as JSON text without ``dropped_frames`` (blocking: JPEG encoding)."""
        body = self.result.model_dump(mode="json")
        e_t = self.ego_to_global
        slots = body["history"]["frames"]
        positions = [{"slot": 0, "timestamp": slots[0]["timestamp"], "stand_in": False, "xy": [0.0, 0.0]}]
        for slot, pose in zip(slots[1:], self.slots):
            xy = [0.0, 0.0] if pose is None else planning_xy(e_t, pose)
            positions.append({"slot": slot["slot"], "timestamp": slot["timestamp"], "stand_in": pose is None, "xy": xy})
        body["type"] = "frame"
        body["ego_history"] = positions
        body["cached_ego"] = [{"timestamp": float(t), "xy": planning_xy(e_t, pose)} for t, pose in self.cached]
        body["heatmap"] = None if self.heatmap is None else heatmap_payload(self.heatmap, *self.bev_range)
        body["thumbnails"] = [{"camera": name, **thumbnail(self.images[i])} for i, name in enumerate(self.cameras)]
        return json.dumps(body, separators=(",", ":"))

    async def message(self, dropped: int) -> str:
        """The JSON text for a watcher that has lost ``dropped`` frames so far."""
        if self._built is None:
            self._built = asyncio.ensure_future(asyncio.to_thread(self.build))
        # shielded: a watcher that disconnects mid-build must not cancel the build the others wait on
        text = await asyncio.shield(self._built)
        # the shared text ends with "}": splice the per-watcher count in instead of re-encoding
        return f'{text[:-1]},"dropped_frames":{int(dropped)}}}'


# --------------------------------------------------------------------------- watchers and the hub


class Watcher:
    """One watch connection: a bounded queue that drops its oldest entry when full."""

    def __init__(self, session_id: str, capacity: int, on_drop: Callable[[], None] | None = None):
        assert capacity >= 1, "a watcher queue holds at least one frame"
        self.session_id = session_id
        self.capacity = capacity
        self.dropped = 0
        self._on_drop = on_drop
        self._items: collections.deque[WatchFrame] = collections.deque()
        self._ready = asyncio.Event()

    def __len__(self) -> int:
        return len(self._items)

    def offer(self, item: WatchFrame) -> None:
        """Queue ``item`` without waiting; when full, the oldest queued frame goes (counted)."""
        if len(self._items) >= self.capacity:
            self._items.popleft()
            self.dropped += 1
            if self._on_drop is not None:
                self._on_drop()
        self._items.append(item)
        self._ready.set()

    def poll(self) -> WatchFrame | None:
        """The oldest queued frame, or ``None`` when there is none."""
        if not self._items:
            self._ready.clear()
            return None
        return self._items.popleft()

    async def next(self) -> WatchFrame:
        """Wait for and take the oldest queued frame."""
        while True:
            item = self.poll()
            if item is not None:
                return item
            await self._ready.wait()


class WatchHub:
    """The watchers of one app, by session; a bounded number of them.

    Args:
        max_watchers: watch connections at once (all sessions); beyond: 503 ``too_many_watchers``.
        queue_frames: frames a watcher may fall behind before its oldest are dropped.
        cameras: camera names in rig (manifest) order.
        bev_range: (x_range, y_range) of the model's BEV grid, ego frame, metres.
        retry_after_s: what a refused watcher is told.
        on_drop: called once per dropped frame (metrics).
    """

    def __init__(
        self,
        max_watchers: int,
        queue_frames: int,
        cameras: Sequence[str] = (),
        bev_range: tuple[Sequence[float], Sequence[float]] = ((-30.0, 30.0), (-15.0, 15.0)),
        retry_after_s: int = 1,
        on_drop: Callable[[], None] | None = None,
    ):
        self.max_watchers = max_watchers
        self.queue_frames = queue_frames
        self.cameras = tuple(cameras)
        self.bev_range = bev_range
        self.retry_after_s = retry_after_s
        self.on_drop = on_drop
        self._by_session: dict[str, list[Watcher]] = {}

    @property
    def count(self) -> int:
        return sum(len(w) for w in self._by_session.values())

    def watchers(self, session_id: str) -> int:
        return len(self._by_session.get(session_id, ()))

    def watching(self, session_id: str) -> bool:
        """True when someone watches ``session_id`` (the planner then asks for the heatmap)."""
        return session_id in self._by_session

    def open(self, session_id: str) -> Watcher:
        """A new watcher of ``session_id``; 503 ``too_many_watchers`` at the limit."""
        if self.count >= self.max_watchers:
            raise Unavailable(
                f"the watcher limit ({self.max_watchers}) is reached; retry later",
                code="too_many_watchers",
                retry_after_s=self.retry_after_s,
            )
        watcher = Watcher(session_id, self.queue_frames, self.on_drop)
        self._by_session.setdefault(session_id, []).append(watcher)
        return watcher

    def close(self, watcher: Watcher) -> None:
        """Forget ``watcher`` (idempotent)."""
        group = self._by_session.get(watcher.session_id)
        if group is not None and watcher in group:
            group.remove(watcher)
            if not group:
                del self._by_session[watcher.session_id]

    def capture(
        self,
        result: Any,
        frame: Any,
        slots: Sequence[Any | None],
        cached: Sequence[Any],
        heatmap: np.ndarray | None,
    ) -> WatchFrame:
        """A :class:`WatchFrame` of one committed frame: references only, no copy, no encoding.

        ``frame`` is the decoded ``FrameInput``; ``slots`` the admission's history
        (``CachedFrame`` or ``None`` per slot); ``cached`` the session's entries after
        this frame.
        """
        return WatchFrame(
            result=result,
            cameras=self.cameras,
            images=frame.images,
            ego_to_global=frame.ego_to_global,
            slots=[None if h is None else h.ego_to_global for h in slots],
            cached=[(e.timestamp, e.ego_to_global) for e in cached],
            heatmap=heatmap,
            bev_range=self.bev_range,
        )

    def publish(self, frames: Sequence[tuple[str, WatchFrame]]) -> int:
        """Offer each (session id, frame) to that session's watchers; never waits. Returns the deliveries."""
        delivered = 0
        for session_id, frame in frames:
            for watcher in self._by_session.get(session_id, ()):
                watcher.offer(frame)
                delivered += 1
        return delivered


__all__ = ["WatchFrame", "WatchHub", "Watcher", "block_mean", "heatmap_payload", "planning_xy", "thumbnail"]
