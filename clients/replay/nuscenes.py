"""Replay one nuScenes scene through the service and score it against the logged drive.

Each keyframe's inputs (cameras resized and cropped as the released test pipeline
does, the key-ego pose, the logged CAN-bus pose and ego status, the released command
rule, the logged future) come from :func:`resworld_data.nuscenes.keyframe_inputs`,
whose module describes them; here they become request frames. The pixels travel
losslessly by default (PNG; ``raw`` also exact, ``jpeg`` q95 is not: ``docs/clients.md``
gives its measured error).

L2 follows the metric (reference section 8.3, VAD "AVG" style): the mean of the
per-step distances up to 1, 2 and 3 s, over samples with all 6 future steps.
"""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.sdk import COMMANDS, FrameResult, ModelInfo, PlanFrame, camera_input, make_frame
from resworld_data.nuscenes import NuScenesTables, keyframe_inputs
from service.schemas import LoggedPose

HORIZONS_S = (1, 2, 3)
STEP_S = 0.5
DEFAULT_IMAGE_FORMAT = "png"  # lossless: the service sees the released pipeline's pixels bit for bit


@dataclass
class ReplayFrame:
    """One sample, ready to send, with its logged future."""

    index: int
    sample_token: str
    timestamp: float  # seconds since the scene's first sample
    frame: PlanFrame
    gt_offsets: np.ndarray  # (6, 2) per-step offsets, planning frame, 0 past the scene end
    gt_valid: np.ndarray  # (6,) bool
    command: int
    command_rule: str = "lidar"

    @property
    def full_future(self) -> bool:
        return bool(self.gt_valid.all())


def scene_frames(
    tables: NuScenesTables,
    scene_name: str,
    info: ModelInfo,
    session_id: str,
    can_bus_dir: str | Path | None = None,
    image_format: str = DEFAULT_IMAGE_FORMAT,
    quality: int = 95,
    max_frames: int | None = None,
) -> Iterator[ReplayFrame]:
    """The scene's samples as request frames for the model ``info`` describes (built lazily)."""
    t0 = None
    hw = (int(info.image_height), int(info.image_width))
    for k in keyframe_inputs(tables, scene_name, list(info.cameras), hw, can_bus_dir, max_frames):
        t0 = k.utime if t0 is None else t0
        cams = {
            name: camera_input(k.pixels[n], k.intrinsics[n], k.cam_to_ego[n], k.post_rot[n], k.post_tran[n], image_format, quality)
            for n, name in enumerate(info.cameras)
        }
        ts = (k.utime - t0) / 1e6
        frame = make_frame(session_id, ts, k.command, k.ego_to_global, cams, k.ego_status, reset=k.index == 0)
        frame = frame.model_copy(update={"can_bus_pose": LoggedPose(**k.can_bus_pose)})
        yield ReplayFrame(k.index, k.sample_token, ts, frame, k.gt_offsets, k.gt_valid, k.command, k.command_rule)


# --------------------------------------------------------------------------- metric


def l2_by_horizon(pred_waypoints: np.ndarray, gt_offsets: np.ndarray) -> dict[str, float]:
    """VAD-style L2: mean distance over the steps up to each horizon (1, 2, 3 s) and their mean."""
    pred = np.asarray(pred_waypoints, dtype=np.float64)
    gt = np.cumsum(np.asarray(gt_offsets, dtype=np.float64), axis=0)
    d = np.linalg.norm(pred - gt, axis=-1)
    out = {f"{k}s": float(d[: int(round(k / STEP_S))].mean()) for k in HORIZONS_S}
    out["avg"] = float(np.mean([out[f"{k}s"] for k in HORIZONS_S]))
    return out


@dataclass
class FrameScore:
    index: int
    sample_token: str
    timestamp: float
    command: str
    final_waypoints: list[list[float]]
    gt_waypoints: list[list[float]]
    full_future: bool
    l2: dict[str, float] | None  # None without all 6 future steps
    stand_ins: int
    total_ms: float


@dataclass
class ReplayResult:
    scene: str
    version: str
    session_id: str
    model: dict[str, Any]
    frames: list[FrameScore] = field(default_factory=list)

    @property
    def scored(self) -> list[FrameScore]:
        return [f for f in self.frames if f.l2 is not None]

    def mean_l2(self) -> dict[str, float] | None:
        scored = self.scored
        if not scored:
            return None
        return {k: float(np.mean([f.l2[k] for f in scored])) for k in scored[0].l2}  # type: ignore[index]

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["mean_l2"] = self.mean_l2()
        out["scored_frames"] = len(self.scored)
        return out


def score(frame: ReplayFrame, result: FrameResult) -> FrameScore:
    pred = np.asarray(result.final_waypoints, dtype=np.float64)
    return FrameScore(
        index=frame.index,
        sample_token=frame.sample_token,
        timestamp=frame.timestamp,
        command=COMMANDS[frame.command],
        final_waypoints=pred.tolist(),
        gt_waypoints=np.cumsum(frame.gt_offsets, axis=0).tolist(),
        full_future=frame.full_future,
        l2=l2_by_horizon(pred, frame.gt_offsets) if frame.full_future else None,
        stand_ins=sum(1 for s in result.history.frames[1:] if s.stand_in),
        total_ms=result.timing.total_ms,
    )


def replay(
    client: Any,
    tables: NuScenesTables,
    scene_name: str,
    transport: str = "http",
    can_bus_dir: str | Path | None = None,
    image_format: str = DEFAULT_IMAGE_FORMAT,
    max_frames: int | None = None,
    session_id: str | None = None,
    keep_session: bool = False,
    on_frame: Any = None,
) -> ReplayResult:
    """Stream the scene through ``client`` (a :class:`clients.sdk.ResWorldClient`), frame by frame.

    ``on_frame(score)`` is called after each reply (the CLI prints from it).
    """
    info = client.model()
    sid = session_id or f"nuscenes-{scene_name}-{secrets.token_hex(3)}"
    result = ReplayResult(scene_name, tables.version, sid, {"name": info.name, "version": info.version, "hash": info.hash, "trained": info.trained})
    frames = scene_frames(tables, scene_name, info, sid, can_bus_dir, image_format, max_frames=max_frames)
    try:
        if transport == "ws":
            with client.stream(sid) as stream:
                for f in frames:
                    _record(result, f, stream.send(f.frame), on_frame)
        else:
            for f in frames:
                _record(result, f, client.plan(f.frame), on_frame)
    finally:
        if not keep_session:
            try:
                client.delete_session(sid)
            except Exception:  # best effort: the scores are what matters
                pass
    return result


def _record(result: ReplayResult, frame: ReplayFrame, reply: FrameResult, on_frame: Any) -> None:
    s = score(frame, reply)
    result.frames.append(s)
    if on_frame is not None:
        on_frame(s)
