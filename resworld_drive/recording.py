"""``resworld drive --record DIR``: every episode and method to an MCAP file for Foxglove Studio.

One file per episode and method, ``DIR/<episode id>.<method>.mcap`` (the key of the
service session and of the page's scene, ``watch.SceneFrame``): each method drives its
own closed loop, so each has its own ego poses on its own timeline, and one file per
timeline is what Foxglove opens. Messages use the Foxglove schemas of ``foxglove-sdk``
and the builders of :mod:`clients.record` (the session recorder's); one message per
planner call on each of these channels, log time the planner input's timestamp:

- ``/camera/<CAM>`` ``foxglove.CompressedImage``: the images the served model was sent
  (the request's PNG/JPEG bytes; raw pixels as lossless PNG); baselines read no pixels
  and get no camera channel;
- ``/tf`` ``foxglove.FrameTransforms``: ``world -> ego``, the simulator's true rear-axle
  pose in the scene's global frame (a watched session can only rebuild odometry), and
  the fixed ``ego -> planning``;
- ``/plan`` ``foxglove.SceneUpdate``: the reply's final and prior trajectories (a
  baseline's plan as ``final``), planning frame;
- ``/scene`` ``foxglove.SceneUpdate``: lanes, route, reference path, driven path and the
  agents (cubes) around the ego, planning frame (the page's scene);
- ``/timing`` JSON (:class:`DriveStepInfo`): the planner call's latency and budget, and
  the service's timing, history and model for a served method;
- ``/scores`` JSON (:class:`watch.RunningScores`): route completion, infractions by kind,
  driving score so far, the step's PDM sub-scores;
- ``/events`` ``foxglove.Log``: infractions as they happen, the episode's end.

The service's reply carries no BEV heatmap (only its watch does): ``resworld record
--session-id <episode id>.<method>`` records a served method's session with its
``/bev`` from the ``--url`` service, or from the drive's ``--watch`` address, where a
``--model-dir`` drive serves its service.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove import messages as fg
from pydantic import BaseModel, Field

from clients.record import (
    CAMERA_TOPIC,
    PLANNING,
    Pose2D,
    Recording,
    color,
    compressed_image,
    dots,
    line,
    scene_entity,
    tf_message,
    to_stamp,
    trajectory_entities,
)
from clients.sdk import FrameResult, PlanFrame, encode_image
from service.schemas import HistoryInfo, ModelRef, Timing

from .episode import EpisodeResult, PlanStep
from .planners import ServiceConnection, ServiceTarget
from .watch import AGENT_KINDS, RunningScores, SceneFrame

LIBRARY = "resworld drive"
AGENT_HEIGHT_M = {"vehicle": 1.6, "pedestrian": 1.8, "static": 3.0}



def _image_bytes(cam: Any) -> bytes:
    """A request camera's image for a ``CompressedImage``: its JPEG/PNG bytes, or its raw pixels as PNG."""
    if cam.image is not None:
        return bytes(cam.image)
    height, width, _ = cam.pixels.shape
    return encode_image(np.frombuffer(cam.pixels.data, np.uint8).reshape(height, width, 3), "png")

class DriveStepInfo(BaseModel):
    """One ``/timing`` message: one planner call of a drive episode."""

    key: str = Field(description="<episode id>.<method>")
    episode_id: str
    method: str
    session_id: str | None = Field(description="the service session (served methods), else null")
    step: int
    timestamp: float = Field(description="the planner input's timestamp (s since the episode start)")
    log_time_ns: int
    command: str
    planner_latency_ms: float = Field(description="the call as the drive timed it")
    budget_ms: float
    over_budget: bool
    timing: Timing | None = Field(None, description="the service's timing (served methods)")
    history: HistoryInfo | None = Field(None, description="the history the service used (served methods)")
    model: ModelRef | None = None
    replay: bool | None = None


# --------------------------------------------------------------------------- the service's replies


class ReplyLog:
    """The last request frame and reply of each session (the recorder takes them after each step)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._last: dict[str, tuple[PlanFrame, FrameResult]] = {}

    def put(self, frame: PlanFrame, result: FrameResult) -> None:
        with self._lock:
            self._last[frame.session_id] = (frame, result)

    def take(self, session_id: str) -> tuple[PlanFrame, FrameResult] | None:
        with self._lock:
            return self._last.pop(session_id, None)


class RecordingConnection(ServiceConnection):
    """The drive's service connection, keeping each session's last frame and reply for its recording."""

    def __init__(self, target: ServiceTarget, replies: ReplyLog, **kwargs: Any):
        super().__init__(target, **kwargs)
        self.replies = replies

    def plan(self, frame: PlanFrame) -> FrameResult:
        result = super().plan(frame)
        self.replies.put(frame, result)
        return result


# --------------------------------------------------------------------------- the scene as entities


def _yaw_quaternion(yaw: float) -> fg.Quaternion:
    return fg.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def scene_message(scene: SceneFrame, at: fg.Timestamp) -> fg.SceneUpdate:
    """The scene as entities in the planning frame.

    Entity ids: ``lanes`` (boundaries and, thinner, lane centres), ``route``, ``reference``
    (line and waypoints), ``driven``, ``agents/<kind>`` (one cube per agent).
    """
    name = f"{scene.method} at step {scene.step}"
    entities = [
        scene_entity("lanes", "lanes", "lane boundaries and centres", at,
                     lines=[line(p, "lane") for p in scene.lane_lines] + [line(p, "lane_centre") for p in scene.lane_centres]),
        scene_entity("route", "route", "the episode's route", at, lines=[line(p, "route") for p in scene.route]),
        scene_entity("reference", "reference", f"reference planner's path ({name})", at,
                     lines=[line(np.vstack([[0.0, 0.0], scene.reference]), "reference")],
                     spheres=dots(scene.reference, "reference")),
        scene_entity("driven", "driven", "the ego's driven path (rear axle)", at, lines=[line(scene.driven, "driven")]),
    ]
    for code, kind in AGENT_KINDS.items():
        boxes = scene.agents[scene.agent_kind == code]
        h = AGENT_HEIGHT_M[kind]
        cubes = [fg.CubePrimitive(pose=fg.Pose(position=fg.Vector3(x=float(b[0]), y=float(b[1]), z=h / 2),
                                               orientation=_yaw_quaternion(float(b[4]))),
                                  size=fg.Vector3(x=float(b[2]), y=float(b[3]), z=h), color=color(kind))
                 for b in boxes]
        entities.append(scene_entity(f"agents/{kind}", kind, f"{kind} agents ({len(cubes)})", at, cubes=cubes))
    return fg.SceneUpdate(entities=entities)


def plan_only_message(plan: np.ndarray, method: str, at: fg.Timestamp) -> fg.SceneUpdate:
    """A baseline's plan (no service reply) as the ``final`` entity."""
    return fg.SceneUpdate(entities=[scene_entity("final", "final", f"{method} plan", at, frame_id=PLANNING,
                                                 lines=[line(plan, "final")], spheres=dots(plan, "final"))])


# --------------------------------------------------------------------------- one episode's file


@dataclass(frozen=True)
class RecordTarget:
    """Where and what one episode's file records."""

    path: Path
    key: str
    episode_id: str
    method: str
    session_id: str | None
    metadata: dict[str, str]


class EpisodeRecording:
    """One episode and method written to MCAP as its steps happen (a :class:`watch.SceneSink`)."""

    def __init__(self, target: RecordTarget, replies: ReplyLog | None = None):
        self.target = target
        self.replies = replies
        self._fh = open(target.path, "wb")
        self.recording = Recording(self._fh)
        self._counts: dict[str, int] | None = None
        self._closed = False
        rec = self.recording
        rec.foxglove_channel("/tf", fg.FrameTransforms)
        rec.foxglove_channel("/plan", fg.SceneUpdate)
        rec.foxglove_channel("/scene", fg.SceneUpdate)
        rec.json_channel("/timing", DriveStepInfo, "resworld.DriveStepInfo")
        rec.json_channel("/scores", RunningScores, "resworld.RunningScores")
        rec.foxglove_channel("/events", fg.Log)

    def write(self, step: PlanStep, scene: SceneFrame) -> None:
        rec, t = self.recording, self.target
        log_ns = rec.clock.log_time(scene.timestamp)
        at, now = to_stamp(log_ns), time.time_ns()
        reply = None
        if t.session_id is not None:
            assert self.replies is not None, "a served method's recording needs the service's replies"
            reply = self.replies.take(t.session_id)
            assert reply is not None and reply[1].timestamp == scene.timestamp, (
                f"no reply of session {t.session_id} at t={scene.timestamp} to record")
        if reply is not None:
            for camera, cam in reply[0].cameras.items():
                topic = CAMERA_TOPIC.format(camera)
                rec.foxglove_channel(topic, fg.CompressedImage)
                rec.write(topic, compressed_image(camera, _image_bytes(cam), at).encode(), log_ns, now)
        rec.write("/tf", tf_message(Pose2D(*scene.pose), at).encode(), log_ns, now)
        plan = (fg.SceneUpdate(entities=trajectory_entities(reply[1], at)) if reply is not None
                else plan_only_message(scene.plan, t.method, at))
        rec.write("/plan", plan.encode(), log_ns, now)
        rec.write("/scene", scene_message(scene, at).encode(), log_ns, now)
        result = None if reply is None else reply[1]
        info = DriveStepInfo(
            key=t.key, episode_id=t.episode_id, method=t.method, session_id=t.session_id, step=scene.step,
            timestamp=scene.timestamp, log_time_ns=log_ns, command=scene.scores.command,
            planner_latency_ms=scene.scores.latency_ms, budget_ms=scene.scores.budget_ms,
            over_budget=scene.scores.latency_ms > scene.scores.budget_ms,
            timing=None if result is None else result.timing, history=None if result is None else result.history,
            model=None if result is None else result.model, replay=None if result is None else result.replay,
        )
        rec.write("/timing", info.model_dump_json().encode(), log_ns, now)
        rec.write("/scores", scene.scores.model_dump_json().encode(), log_ns, now)
        counts = scene.scores.infractions
        if self._counts is not None:
            for kind, n in counts.items():
                if n > self._counts[kind]:
                    rec.log_event(fg.LogLevel.Warning, f"{kind} infraction at t = {scene.timestamp:.2f} s "
                                  f"({n} so far)", log_ns, now)
        self._counts = dict(counts)
        rec.frames += 1

    def finish(self, result: EpisodeResult | None, scores: RunningScores | None) -> None:
        """The file's summary and metadata; an episode that raised is finished too, marked so."""
        if self._closed:
            return
        self._closed = True
        rec = self.recording
        end = "error" if result is None else result.end_reason
        try:
            if rec.clock.last_ns is not None:
                text = (f"episode ended: {end}" if result is None else
                        f"episode ended: {end}, route completion {result.route_completion:.3f}")
                rec.log_event(fg.LogLevel.Info if result is not None else fg.LogLevel.Error, text, rec.clock.last_ns,
                              time.time_ns())
            meta = {**self.target.metadata, "key": self.target.key, "episode_id": self.target.episode_id,
                    "method": self.target.method, "session_id": self.target.session_id or "", "end_reason": end,
                    "world_frame": "the scene's global frame: the simulator's true ego pose",
                    "final_scores": "" if scores is None else scores.model_dump_json()}
            rec.finish(meta)
        finally:
            self._fh.close()


def record_target(directory: Path, key: str, episode_id: str, method: str, session_id: str | None,
                   metadata: dict[str, Any]) -> RecordTarget:
    """The file of one episode and method under ``directory``."""
    return RecordTarget(path=Path(directory) / f"{key}.mcap", key=key, episode_id=episode_id, method=method,
                        session_id=session_id, metadata={k: str(v) if not isinstance(v, str) else v
                                                         for k, v in metadata.items()})


__all__ = ["DriveStepInfo", "EpisodeRecording", "RecordTarget", "RecordingConnection", "ReplyLog", "plan_only_message",
           "record_target", "scene_message"]
