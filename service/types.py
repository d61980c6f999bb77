"""The service's own value types: a decoded frame, a cached frame, an engine job and its output.

Everything that holds or moves session history (:mod:`service.sessions`,
:mod:`service.store`, :mod:`service.validation`) imports these from here, not from
:mod:`service.engine`, so that reading or writing history never loads onnxruntime.
Only the engine (which does load it) ever puts a device array (an onnxruntime
``OrtValue``) into a :class:`CachedFrame`; the two helpers below reach for
``resworld_runtime.device`` only when they meet one, and by then it is loaded.

:class:`CachedFrame` is the one cached-entry type: what a session keeps per frame in
memory, and (``to_bytes`` / ``from_bytes``, lossless) what an external history store
holds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Sequence

import numpy as np

if TYPE_CHECKING:
    from resworld_runtime.device import Array


def array_nbytes(a: Any) -> int:
    """Bytes an array holds, on the host or (an ``OrtValue``) on the model's device."""
    if isinstance(a, np.ndarray):
        return int(a.nbytes)
    from resworld_runtime.device import array_nbytes as device_nbytes  # only the engine makes device arrays

    return device_nbytes(a)


def to_host(a: Any) -> np.ndarray:
    """A numpy array: the array itself, or a device-to-host copy of an ``OrtValue``."""
    if isinstance(a, np.ndarray):
        return a
    from resworld_runtime.device import to_host as device_to_host  # only the engine makes device arrays

    return device_to_host(a)


@dataclass(frozen=True, eq=False)
class FrameInput:
    """One validated, decoded frame in the manifest's camera order."""

    timestamp: float
    command: int  # 0 right, 1 left, 2 straight
    images: np.ndarray  # (N, H, W, 3) uint8 RGB
    intrinsics: np.ndarray  # (N, 3, 3) float64
    cam_to_ego: np.ndarray  # (N, 4, 4) float64
    post_rot: np.ndarray  # (N, 3, 3) float64
    post_tran: np.ndarray  # (N, 3) float64
    ego_to_global: np.ndarray  # (4, 4) float64
    can_bus_row: np.ndarray  # (18,) float64, absolute part (resworld.geometry.can_bus_row)


@dataclass(frozen=True, eq=False)
class CachedFrame:
    """What a session keeps of one past frame: its stage output and what re-aligning it needs."""

    timestamp: float
    ego_to_global: np.ndarray  # (4, 4) float64
    can_bus_row: np.ndarray  # (18,) float64
    # warp: bev (E, Hb, Wb); project: frustum (N, C, D, Wf); float32, owned. A numpy array, or
    # with IO binding an OrtValue on the model's device (resworld_runtime.device)
    features: Array
    intrinsics: np.ndarray | None = None  # project mode only: (N, 3, 3)
    cam_to_ego: np.ndarray | None = None  # (N, 4, 4)
    post_rot: np.ndarray | None = None  # (N, 3, 3)
    post_tran: np.ndarray | None = None  # (N, 3)

    @property
    def nbytes(self) -> int:
        """Bytes held, host and device together."""
        arrays = (self.ego_to_global, self.can_bus_row, self.features, self.intrinsics, self.cam_to_ego, self.post_rot, self.post_tran)
        return int(sum(array_nbytes(a) for a in arrays if a is not None))

    def arrays(self) -> tuple[np.ndarray | None, ...]:
        """Every array as numpy (device features are copied to the host)."""
        return tuple(None if a is None else to_host(a) for a in (
            self.ego_to_global, self.can_bus_row, self.features, self.intrinsics, self.cam_to_ego, self.post_rot, self.post_tran,
        ))  # fmt: skip

    ARRAY_FIELDS: ClassVar[tuple[str, ...]] = (
        "ego_to_global", "can_bus_row", "features", "intrinsics", "cam_to_ego", "post_rot", "post_tran",
    )  # fmt: skip
    MAGIC: ClassVar[bytes] = b"RWCF1\n"

    def to_bytes(self) -> bytes:
        """Lossless: a JSON header (timestamp, each array's dtype and shape) then the raw arrays."""
        arrays = list(zip(self.ARRAY_FIELDS, self.arrays()))
        header = {
            "timestamp": self.timestamp,
            "arrays": [None if a is None else [name, a.dtype.str, list(a.shape)] for name, a in arrays],
        }
        head = json.dumps(header).encode()
        parts = [self.MAGIC, len(head).to_bytes(4, "little"), head]
        parts += [np.ascontiguousarray(a).tobytes() for _, a in arrays if a is not None]
        return b"".join(parts)

    @classmethod
    def from_bytes(cls, data: bytes) -> "CachedFrame":
        """The inverse of :meth:`to_bytes` (arrays own their memory); ValueError on a foreign blob."""
        if not data.startswith(cls.MAGIC):
            raise ValueError("not a cached frame (bad magic)")
        at = len(cls.MAGIC)
        size = int.from_bytes(data[at : at + 4], "little")
        header = json.loads(data[at + 4 : at + 4 + size])
        at += 4 + size
        fields: dict[str, np.ndarray | None] = {name: None for name in cls.ARRAY_FIELDS}
        for spec in header["arrays"]:
            if spec is None:
                continue
            name, dtype, shape = spec
            dt = np.dtype(dtype)
            count = int(np.prod(shape, dtype=np.int64))
            end = at + count * dt.itemsize
            if end > len(data) or name not in fields:
                raise ValueError(f"cached frame blob is truncated or has an unknown array {name!r}")
            fields[name] = np.frombuffer(data, dt, count, at).reshape(shape).copy()
            at = end
        if at != len(data):
            raise ValueError("cached frame blob has trailing bytes")
        return cls(timestamp=float(header["timestamp"]), **fields)  # type: ignore[arg-type]


@dataclass(eq=False)
class PlanJob:
    """One new frame and its T - 1 history slots (``None`` = the current frame stands in)."""

    frame: FrameInput
    history: Sequence[CachedFrame | None]
    enqueued: float = 0.0  # time.perf_counter() at submit
    want_heatmap: bool = False  # someone watches the session: also return PlanOutput.heatmap


@dataclass(eq=False)
class PlanOutput:
    """What the engine returns for one job: trajectories, timings, the frame to cache."""

    prior_trajectory: np.ndarray  # (modes, steps, 2) per-step offsets, planning frame, m
    final_trajectory: np.ndarray  # (modes, steps, 2)
    cached: CachedFrame  # the new frame, ready to append to its session
    queue_ms: float
    image_ms: float
    bev_ms: float
    head_ms: float
    batch_size: int
    # (Hb, Wb) float32 per-cell L2 norm over channels of the head's slot-0 BEV (warp: the new
    # frame's bev; project: bev[b, 0]); only for a job with want_heatmap
    heatmap: np.ndarray | None = None
    # device features only: whether cached.features is finite, measured on the device (not
    # copied back to check); a numpy cached.features is checked by non_finite() itself
    features_finite: bool | None = None

    def non_finite(self) -> str | None:
        """The first output that holds a NaN or infinity (``None`` when all are finite).

        Checked before a frame is committed: a non-finite cached feature would poison
        every later plan of its session.
        """
        for name, array in (("final_trajectory", self.final_trajectory), ("prior_trajectory", self.prior_trajectory)):
            if not np.isfinite(array).all():
                return name
        features = self.cached.features
        if not (np.isfinite(features).all() if isinstance(features, np.ndarray) else self.features_finite):
            return "cached features (the frame's bev or frustum)"
        return None


@dataclass(frozen=True)
class BatchStats:
    """Sizes and stage seconds of one onnxruntime batch (for the metrics)."""

    size: int
    image_s: float
    bev_s: float
    head_s: float


__all__ = ["BatchStats", "CachedFrame", "FrameInput", "PlanJob", "PlanOutput", "array_nbytes", "to_host"]
