"""``resworld record``: what a session's watchers receive, written to an MCAP file for Foxglove Studio.

    resworld record --url http://127.0.0.1:8000 --session-id car-1 --out car-1.mcap [--frames N] [--api-key KEY]

Connects to ``WS /v1/sessions/{id}/watch`` (``docs/api.md``) and writes every frame
message until Ctrl-C / SIGTERM, ``--frames`` frames, or the server closing the watch;
the file is then finished (summary, chunk and message indexes), so a recording
stopped by a signal opens like any other. Messages use the Foxglove schemas of the
``foxglove-sdk`` package (protobuf), written with the ``mcap`` package's writer, which
sets the publish time (the receive time) apart from the log time (the frame's time).

Channels (``docs/viewer.md``, "Recordings"):

- ``/camera/<CAM>`` ``foxglove.CompressedImage``: each camera's thumbnail, bytes as sent;
- ``/tf`` ``foxglove.FrameTransforms``: ``world -> ego`` and the fixed ``ego -> planning``;
- ``/plan`` ``foxglove.SceneUpdate``: final, prior and other modes' trajectories, history
  and cached ego positions, in the ``planning`` frame (x right, y forward: the API's own numbers);
- ``/bev`` ``foxglove.Grid``: the BEV feature heatmap, in the ``planning`` frame;
- ``/timing`` JSON (a JSON Schema): timing, command, history, dropped frames, model;
- ``/events`` ``foxglove.Log``: history resets, dropped frames, pose-chain breaks.

Log times are the frames' timestamps in nanoseconds on a monotone session clock
(:class:`SessionClock`). The watch message carries no global ego pose, only the
positions of the session's cached frames in the current planning frame, so ``world``
is an odometry frame rebuilt from those (:class:`EgoOdometry`): 2-D, anchored at the
first recorded frame.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any
from urllib.parse import quote, urlencode

import httpx
import numpy as np
from foxglove import messages as fg
from mcap.writer import CompressionType, Writer
from pydantic import BaseModel, Field
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from clients.sdk import APIError, ResWorldClient
from clients.sdk.stream import websocket_url
from service.schemas import CommandName, FrameResult, HistoryInfo, ModelRef, Timing

WORLD, EGO, PLANNING = "world", "ego", "planning"  # the frames of /tf
CAMERA_TOPIC = "/camera/{}"
RESTART_STEP_NS = 100_000_000  # a frame whose timestamp does not advance lands 100 ms after the last one
RECV_POLL_S = 0.25  # how often the receive loop looks at the stop flag
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
LOG_NAME = "resworld.record"
LIBRARY = "resworld record"

# the viewer's colours (service/viewer/static/viewer.js), RGBA 0..1; the scene's (a drive
# episode's: resworld_drive.recording) after the plan's
COLORS = {
    "final": (1.0, 90 / 255, 54 / 255, 1.0),
    "prior": (54 / 255, 194 / 255, 1.0, 1.0),
    "mode": (138 / 255, 148 / 255, 160 / 255, 0.55),
    "history": (1.0, 210 / 255, 63 / 255, 1.0),
    "cached": (1.0, 210 / 255, 63 / 255, 0.35),
    "lane": (1.0, 1.0, 1.0, 0.35),
    "lane_centre": (1.0, 1.0, 1.0, 0.15),
    "route": (0.0, 114 / 255, 178 / 255, 0.45),
    "reference": (240 / 255, 228 / 255, 66 / 255, 1.0),
    "driven": (200 / 255, 200 / 255, 200 / 255, 1.0),
    "vehicle": (213 / 255, 94 / 255, 0.0, 0.8),
    "pedestrian": (204 / 255, 121 / 255, 167 / 255, 0.9),
    "static": (110 / 255, 110 / 255, 110 / 255, 0.8),
}
LINE_WIDTH_M = {"final": 0.3, "prior": 0.15, "mode": 0.1, "history": 0.15, "lane": 0.12, "lane_centre": 0.06,
                "route": 1.5, "reference": 0.2, "driven": 0.15}
DOT_M = {"final": 0.5, "history": 0.6, "cached": 0.35, "reference": 0.45}

# ego (x forward, y left) -> planning (x right, y forward): a -90 degree turn about z (docs/conventions.md)
EGO_TO_PLANNING_Q = (0.0, 0.0, -math.sqrt(0.5), math.sqrt(0.5))


# --------------------------------------------------------------------------- time and pose


class SessionClock:
    """Frame timestamps (s) to strictly increasing log times (ns).

    ``round(t * 1e9)`` plus an offset that starts so the first time is not negative and
    grows whenever a frame's time does not advance (a client reset back in time), so the
    frame then lands :data:`RESTART_STEP_NS` after the previous one.
    """

    def __init__(self) -> None:
        self.offset_ns: int | None = None
        self.last_ns: int | None = None

    def log_time(self, timestamp: float) -> int:
        ns = round(timestamp * 1e9)
        if self.offset_ns is None:
            self.offset_ns = max(0, -ns)
        t = ns + self.offset_ns
        if self.last_ns is not None and t <= self.last_ns:
            self.offset_ns += self.last_ns + RESTART_STEP_NS - t
            t = self.last_ns + RESTART_STEP_NS
        self.last_ns = t
        return t


@dataclass
class Pose2D:
    x: float
    y: float
    yaw: float  # rad, counter-clockwise from world x


def ego_xy(planning_xy: Sequence[float]) -> tuple[float, float]:
    """Planning (x right, y forward) to ego (x forward, y left): (x, y)_ego = (y, -x)_planning."""
    return float(planning_xy[1]), -float(planning_xy[0])


class EgoOdometry:
    """World poses from the cached frames' positions each watch message holds.

    A frame message places every frame the session keeps in the current frame
    (``cached_ego``). With two or more of them already placed in the world, the
    current pose is their rigid 2-D alignment (Kabsch), exact up to float rounding.
    With one, the car is taken to have driven a circular arc from it (heading changes
    by twice the chord's angle); standing still or going backwards, to keep its
    heading. The first frame of a chain (the recording's, or after a history reset,
    which empties the cache) is placed at the last known pose: the world is the first
    frame's ego, and a reset's jump is not observable.

    The first frame's own heading is a guess (no earlier frame constrains it); every
    later pose relative to another later one is exact on an arc or with two placed frames.
    """

    MIN_SPREAD_M = 0.1  # placed frames closer than this give no heading (a car standing still)
    MIN_MOTION_M = 0.05

    def __init__(self) -> None:
        self.placed: dict[float, Pose2D] = {}  # timestamp -> pose, frames of the current chain
        self.last = Pose2D(0.0, 0.0, 0.0)

    def update(self, timestamp: float, cached: Sequence[tuple[float, tuple[float, float]]], reset: bool) -> tuple[Pose2D, str]:
        """The pose of the frame at ``timestamp`` and how it was found (``anchor``, ``aligned``, ``arc``, ``lost``).

        ``cached``: (timestamp, ego-frame xy) of every frame the session keeps, the current included.
        """
        if reset:
            self.placed = {}
        pairs = [(self.placed[t], xy) for t, xy in cached if t != timestamp and t in self.placed]
        if not self.placed:
            pose, how = self.last, "anchor"
        elif len(pairs) >= 2 and _spread([xy for _, xy in pairs]) >= self.MIN_SPREAD_M:
            pose, how = _align(pairs), "aligned"
        elif pairs:
            pose, how = _arc(*pairs[-1], self.MIN_MOTION_M), "arc"
        else:  # none of the placed frames is cached any more (frames lost in between)
            pose, how = self.last, "lost"
        pose = Pose2D(pose.x, pose.y, pose.yaw)
        kept = {t for t, _ in cached}
        self.placed = {t: p for t, p in self.placed.items() if t in kept}
        self.placed[timestamp] = pose
        self.last = pose
        return pose, how


def _spread(points: Sequence[tuple[float, float]]) -> float:
    p = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


def _align(pairs: Sequence[tuple[Pose2D, tuple[float, float]]]) -> Pose2D:
    """The pose (R, t) with world ~ R @ ego + t over the pairs, least squares (2-D Kabsch)."""
    w = np.array([[p.x, p.y] for p, _ in pairs], dtype=np.float64)
    e = np.array([xy for _, xy in pairs], dtype=np.float64)
    wc, ec = w - w.mean(axis=0), e - e.mean(axis=0)
    yaw = math.atan2(float(np.sum(ec[:, 0] * wc[:, 1] - ec[:, 1] * wc[:, 0])), float(np.sum(ec * wc)))
    t = w.mean(axis=0) - _rot(yaw) @ e.mean(axis=0)
    return Pose2D(float(t[0]), float(t[1]), yaw)


def _arc(placed: Pose2D, xy: tuple[float, float], min_motion_m: float) -> Pose2D:
    """The pose from one placed frame seen at ``xy`` (ego frame of the new one), on a circular arc.

    On an arc the chord from the old to the new position points along the mean of the
    two headings; seen from the new frame it is at angle ``a``, so yaw = yaw_old - 2a.
    """
    chord = (-xy[0], -xy[1])  # old -> new, in the new ego frame
    a = math.atan2(chord[1], chord[0])
    forward = math.hypot(*chord) >= min_motion_m and abs(a) < math.pi / 4
    yaw = placed.yaw - 2.0 * a if forward else placed.yaw
    t = np.array([placed.x, placed.y]) - _rot(yaw) @ np.asarray(xy, dtype=np.float64)
    return Pose2D(float(t[0]), float(t[1]), yaw)


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


# --------------------------------------------------------------------------- message builders


def to_stamp(ns: int) -> fg.Timestamp:
    return fg.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def color(kind: str) -> fg.Color:
    r, g, b, a = COLORS[kind]
    return fg.Color(r=r, g=g, b=b, a=a)


def points(xys: Sequence[Sequence[float]]) -> list[fg.Point3]:
    return [fg.Point3(x=float(x), y=float(y), z=0.0) for x, y in xys]


def metadata(**pairs: str) -> list[fg.KeyValuePair]:
    return [fg.KeyValuePair(key=k, value=v) for k, v in pairs.items()]


def line(xys: Sequence[Sequence[float]], kind: str) -> fg.LinePrimitive:
    return fg.LinePrimitive(
        type=fg.LinePrimitiveLineType.LineStrip, pose=identity_pose(), thickness=LINE_WIDTH_M[kind],
        points=points(xys), color=color(kind),
    )


def dots(xys: Sequence[Sequence[float]], kind: str) -> list[fg.SpherePrimitive]:
    d = DOT_M[kind]
    return [
        fg.SpherePrimitive(pose=fg.Pose(position=fg.Vector3(x=float(x), y=float(y), z=0.0), orientation=fg.Quaternion(w=1.0)),
                           size=fg.Vector3(x=d, y=d, z=d), color=color(kind))
        for x, y in xys
    ]


def identity_pose() -> fg.Pose:
    return fg.Pose(position=fg.Vector3(), orientation=fg.Quaternion(w=1.0))


def compressed_image(camera: str, data: bytes, at: fg.Timestamp) -> fg.CompressedImage:
    """One camera's JPEG or PNG bytes as they are, the format from their magic bytes."""
    fmt = "png" if data.startswith(b"\x89PNG") else "jpeg"
    return fg.CompressedImage(timestamp=at, frame_id=f"camera/{camera}", data=data, format=fmt)


def image_message(thumb: dict[str, Any], at: fg.Timestamp) -> fg.CompressedImage:
    """One camera thumbnail as sent (``jpeg`` today; ``png`` the same way)."""
    key = "jpeg" if "jpeg" in thumb else "png"
    return compressed_image(thumb["camera"], base64.b64decode(thumb[key]), at)


def tf_message(pose: Pose2D, stamp: fg.Timestamp) -> fg.FrameTransforms:
    """``world -> ego`` (the child's pose in the parent) and the fixed ``ego -> planning``."""
    half = pose.yaw / 2.0
    qx, qy, qz, qw = EGO_TO_PLANNING_Q
    return fg.FrameTransforms(transforms=[
        fg.FrameTransform(timestamp=stamp, parent_frame_id=WORLD, child_frame_id=EGO,
                          translation=fg.Vector3(x=pose.x, y=pose.y, z=0.0),
                          rotation=fg.Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))),
        fg.FrameTransform(timestamp=stamp, parent_frame_id=EGO, child_frame_id=PLANNING,
                          translation=fg.Vector3(), rotation=fg.Quaternion(x=qx, y=qy, z=qz, w=qw)),
    ])


def scene_entity(eid: str, kind: str, name: str, at: fg.Timestamp, frame_id: str = PLANNING,
                 meta: dict[str, str] | None = None, **prims: Any) -> fg.SceneEntity:
    """One entity of a ``SceneUpdate``: its id, ``kind`` and ``name`` (and ``meta``) as metadata, its primitives."""
    pairs = metadata(name=name, kind=kind, **(meta or {}))
    return fg.SceneEntity(timestamp=at, frame_id=frame_id, id=eid, metadata=pairs, **prims)


def trajectory_entities(result: FrameResult, at: fg.Timestamp) -> list[fg.SceneEntity]:
    """A reply's trajectories in the planning frame: ``final``, ``prior`` (the commanded mode) and
    ``mode/<name>`` (the other modes' final trajectories, when the reply has them)."""
    final, prior, command = result.final_waypoints, result.prior_waypoints, result.command
    meta = {"command": command}
    entities = [
        scene_entity("final", "final", f"final trajectory ({command})", at, meta=meta,
                     lines=[line(final, "final")], spheres=dots(final, "final")),
        scene_entity("prior", "prior", f"prior trajectory ({command})", at, meta=meta, lines=[line(prior, "prior")]),
    ]
    for name, mode in (result.modes or {}).items():
        if name != command:
            entities.append(scene_entity(f"mode/{name}", "mode", f"final trajectory ({name}, not commanded)", at, meta=meta,
                                         lines=[line(mode.final_waypoints, "mode")]))
    return entities


def plan_message(msg: dict[str, Any], result: FrameResult, stamp: fg.Timestamp) -> fg.SceneUpdate:
    """The trajectories and ego positions as entities in the planning frame, the API's numbers as they are.

    Entity ids: those of :func:`trajectory_entities`, ``history`` (the chosen history
    frames, oldest first, ending at the ego), ``cached`` (every frame the session keeps).
    """
    meta = {"command": result.command}
    entities = trajectory_entities(result, stamp)
    used = sorted((h for h in msg.get("ego_history", []) if not h["stand_in"]), key=lambda h: -h["slot"])
    history = [h["xy"] for h in used]
    entities.append(scene_entity("history", "history", "history frames the model used", stamp, meta=meta,
                                 lines=[line(history, "history")], spheres=dots(history, "history")))
    cached = [c["xy"] for c in msg.get("cached_ego", [])]
    entities.append(scene_entity("cached", "cached", "frames the session keeps", stamp, meta=meta,
                                 spheres=dots(cached, "cached")))
    return fg.SceneUpdate(entities=entities)


def bev_message(heatmap: dict[str, Any], stamp: fg.Timestamp) -> fg.Grid:
    """The heatmap as a grid in the planning frame: fields ``norm`` (float32) and ``intensity`` (uint8, as sent).

    The payload's row 0 is the forward-most band; a Grid's rows run along +y from its
    origin (the rear-left corner here), so the rows are flipped.
    """
    rows, cols = heatmap["shape"]
    cells = np.frombuffer(base64.b64decode(heatmap["data"]), np.uint8).reshape(rows, cols)[::-1]
    lo, hi = float(heatmap["min"]), float(heatmap["max"])
    packed = np.zeros((rows, cols), dtype=[("norm", "<f4"), ("intensity", "u1")])
    packed["norm"] = lo + cells * ((hi - lo) / 255.0)
    packed["intensity"] = cells
    (x0, x1), (y0, y1) = heatmap["extent_m"]["x"], heatmap["extent_m"]["y"]
    origin = fg.Pose(position=fg.Vector3(x=float(x0), y=float(y0), z=-0.05), orientation=fg.Quaternion(w=1.0))
    return fg.Grid(
        timestamp=stamp, frame_id=PLANNING, pose=origin, column_count=cols,
        cell_size=fg.Vector2(x=(x1 - x0) / cols, y=(y1 - y0) / rows), row_stride=cols * 5, cell_stride=5,
        fields=[fg.PackedElementField(name="norm", offset=0, type=fg.PackedElementFieldNumericType.Float32),
                fg.PackedElementField(name="intensity", offset=4, type=fg.PackedElementFieldNumericType.Uint8)],
        data=packed.tobytes(),
    )


class FrameInfo(BaseModel):
    """One ``/timing`` message: what a frame's reply says besides the waypoints."""

    session_id: str
    timestamp: float = Field(description="the frame's own timestamp (s); the log time is the session clock's")
    log_time_ns: int = Field(description="the message's log time on the recording's session clock")
    command: CommandName
    replay: bool
    dropped_frames: int = Field(description="frames the recorder's watch lost so far (it fell behind)")
    pose_source: str = Field(description="how world -> ego was found: anchor, aligned, arc, lost")
    timing: Timing
    history: HistoryInfo
    model: ModelRef


def inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` with every ``$ref`` to its ``$defs`` replaced by the definition (one self-contained document)."""
    defs = schema.get("$defs", {})

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            if "$ref" in node:
                return walk(defs[node["$ref"].rsplit("/", 1)[-1]])
            return {k: walk(v) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


# --------------------------------------------------------------------------- the recording


@dataclass
class Recording:
    """An MCAP file being written: channels by topic, messages counted; :meth:`finish` writes the summary."""

    out: IO[bytes]
    writer: Writer = field(init=False)
    channels: dict[str, int] = field(default_factory=dict)  # topic -> channel id
    schema_of: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    counts: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    dropped: int = 0
    stopped: str = ""  # why the recording ended
    clock: SessionClock = field(default_factory=SessionClock)
    odometry: EgoOdometry = field(default_factory=EgoOdometry)
    _schemas: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.writer = Writer(self.out, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=LIBRARY)

    def open_channels(self, cameras: Sequence[str]) -> None:
        """Every topic up front, so a recording without frames still lists them."""
        for name in cameras:
            self.foxglove_channel(CAMERA_TOPIC.format(name), fg.CompressedImage)
        self.foxglove_channel("/tf", fg.FrameTransforms)
        self.foxglove_channel("/plan", fg.SceneUpdate)
        self.foxglove_channel("/bev", fg.Grid)
        self.json_channel("/timing", FrameInfo, "resworld.FrameInfo")
        self.foxglove_channel("/events", fg.Log)

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self.writer.register_schema(name=name, encoding=encoding, data=data)
        return self._schemas[name]

    def foxglove_channel(self, topic: str, kind: Any) -> int:
        """The channel of ``topic`` with the foxglove-sdk schema of ``kind`` (registered on first use)."""
        if topic not in self.channels:
            schema = kind.get_schema()
            sid = self._schema(schema.name, schema.encoding, schema.data)
            self.channels[topic] = self.writer.register_channel(topic=topic, message_encoding=schema.encoding, schema_id=sid)
            self.schema_of[topic] = schema.name
            self.counts[topic] = 0
        return self.channels[topic]

    def json_channel(self, topic: str, model: type[BaseModel], name: str) -> int:
        """The JSON channel of ``topic`` whose schema is ``model``'s JSON Schema, called ``name``."""
        if topic not in self.channels:
            schema = inline_refs(model.model_json_schema())
            sid = self._schema(name, "jsonschema", json.dumps(schema).encode())
            self.channels[topic] = self.writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self.schema_of[topic] = name
            self.counts[topic] = 0
        return self.channels[topic]

    def write(self, topic: str, data: bytes, log_ns: int, receive_ns: int) -> None:
        """One message on an open channel; ``receive_ns`` is its publish time."""
        self.writer.add_message(self.channels[topic], log_time=log_ns, data=data, publish_time=receive_ns, sequence=self.counts[topic])
        self.counts[topic] += 1

    def log_event(self, level: Any, text: str, log_ns: int, receive_ns: int) -> None:
        self.foxglove_channel("/events", fg.Log)
        message = fg.Log(timestamp=to_stamp(log_ns), level=level, message=text, name=LOG_NAME)
        self.write("/events", message.encode(), log_ns, receive_ns)

    def write_frame(self, msg: dict[str, Any], receive_ns: int) -> None:
        """One ``{"type": "frame", ...}`` watch message on every channel."""
        result = FrameResult.model_validate({k: msg[k] for k in FrameResult.model_fields if k in msg})
        log_ns = self.clock.log_time(result.timestamp)
        stamp = to_stamp(log_ns)
        history, at = result.history, f"t = {result.timestamp:.3f} s"
        if history.reset:
            self.log_event(fg.LogLevel.Info, f"history reset ({history.reset_reason or 'reset'}) at {at}", log_ns, receive_ns)
        dropped = int(msg.get("dropped_frames", 0))
        if dropped > self.dropped:
            lost = f"{dropped - self.dropped} frame(s) lost before {at}: the recorder fell behind"
            self.log_event(fg.LogLevel.Warning, lost, log_ns, receive_ns)
            self.dropped = dropped
        cached = [(float(c["timestamp"]), ego_xy(c["xy"])) for c in msg.get("cached_ego", [])]
        pose, how = self.odometry.update(result.timestamp, cached, history.reset)
        if how == "lost":
            broken = f"pose chain broken at {at}: no earlier recorded frame is still cached; the ego stays at its last pose"
            self.log_event(fg.LogLevel.Warning, broken, log_ns, receive_ns)
        for thumb in msg.get("thumbnails", []):
            topic = CAMERA_TOPIC.format(thumb["camera"])
            self.foxglove_channel(topic, fg.CompressedImage)
            self.write(topic, image_message(thumb, stamp).encode(), log_ns, receive_ns)
        self.write("/tf", tf_message(pose, stamp).encode(), log_ns, receive_ns)
        self.write("/plan", plan_message(msg, result, stamp).encode(), log_ns, receive_ns)
        if msg.get("heatmap") is not None:
            self.write("/bev", bev_message(msg["heatmap"], stamp).encode(), log_ns, receive_ns)
        info = FrameInfo(
            session_id=result.session_id, timestamp=result.timestamp, log_time_ns=log_ns, command=result.command,
            replay=result.replay, dropped_frames=dropped, pose_source=how, timing=result.timing, history=history, model=result.model,
        )
        self.write("/timing", info.model_dump_json().encode(), log_ns, receive_ns)
        self.frames += 1

    def finish(self, metadata: dict[str, str]) -> None:
        self.writer.add_metadata("recording", {**metadata, "frames": str(self.frames)})
        self.writer.finish()


# --------------------------------------------------------------------------- the watch


class RecordError(Exception):
    """A refusal or an unreachable server, said in one line."""


def watch_url(base_url: str, session_id: str, api_key: str | None) -> str:
    """The watch websocket of ``session_id``, with ``?session_id=`` (for routers) and ``token`` as the viewer sends them."""
    query = {"session_id": session_id}
    if api_key:
        query["token"] = api_key
    return f"{websocket_url(base_url.rstrip('/'))}/v1/sessions/{quote(session_id, safe='')}/watch?{urlencode(query)}"


def http_url(base_url: str) -> str:
    for ws, http in (("wss://", "https://"), ("ws://", "http://")):
        if base_url.startswith(ws):
            return http + base_url[len(ws):]
    return base_url


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` instead of raising, so the file is finished between messages.

    Only the main thread may install handlers; elsewhere (a caller's thread) nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _refusal(text: str | bytes) -> str | None:
    try:
        payload = json.loads(text)
    except ValueError:
        return None
    error = payload.get("error") if isinstance(payload, dict) else None
    return None if not isinstance(error, dict) else f"{error.get('code')}: {error.get('message')}"


def _model_info(base: str, api_key: str | None) -> Any:
    """``GET /v1/model`` (the cameras, and a clear error when the server is away or refuses)."""
    try:
        with ResWorldClient(base, api_key=api_key, timeout_s=10.0) as client:
            return client.model()
    except httpx.HTTPError as exc:
        raise RecordError(f"cannot reach the server at {base}: {type(exc).__name__}: {exc}") from None
    except APIError as exc:
        hint = "" if api_key else " (does it need --api-key?)"
        raise RecordError(f"the server at {base} refused GET /v1/model: {exc}{hint}") from None


@contextlib.contextmanager
def _watch(base: str, session_id: str, api_key: str | None) -> Iterator[tuple[Any, dict[str, Any]]]:
    """The open watch socket and its hello; the server's refusal (bad id, key, watcher limit) raised as said."""
    try:
        opened = connect(watch_url(base, session_id, api_key), open_timeout=10.0, max_size=MAX_MESSAGE_BYTES)
    except (OSError, TimeoutError) as exc:
        raise RecordError(f"cannot open the watch of session {session_id!r} at {base}: {type(exc).__name__}: {exc}") from None
    with opened as ws:
        try:
            first = ws.recv(timeout=10.0)
        except (ConnectionClosed, TimeoutError) as exc:
            raise RecordError(f"the server closed the watch of session {session_id!r} before saying hello: {exc}") from None
        refused = _refusal(first)
        if refused is not None:
            raise RecordError(f"the server refused to watch session {session_id!r}: {refused}")
        yield ws, json.loads(first)


def _receive(ws: Any, recording: Recording, frames: int | None, stop: threading.Event) -> str:
    """Write frame messages until ``frames``, ``stop`` or the watch ends; returns why it stopped."""
    while not stop.is_set():
        if frames is not None and recording.frames >= frames:
            return f"{frames} frames recorded"
        try:
            text = ws.recv(timeout=RECV_POLL_S)
        except TimeoutError:
            continue
        except ConnectionClosed as exc:
            return f"the server closed the watch ({exc})"
        received = time.time_ns()
        msg = json.loads(text)
        if msg.get("type") == "frame":
            recording.write_frame(msg, received)
        elif "error" in msg:
            return f"the server ended the watch: {_refusal(text)}"
    return "stopped by a signal"


def record(
    url: str,
    session_id: str,
    out: Path,
    frames: int | None = None,
    api_key: str | None = None,
    stop: threading.Event | None = None,
    log: Any = None,
) -> Recording:
    """Record the watch of ``session_id`` into ``out`` until ``frames`` frames, ``stop``, or the watch closes.

    Raises :class:`RecordError` before anything is written when the server cannot be
    reached or refuses; once recording starts, the file is always finished.
    """
    stop = stop or threading.Event()
    log = log or (lambda line: print(line, flush=True))
    base = http_url(url.rstrip("/"))
    info = _model_info(base, api_key)
    with _watch(base, session_id, api_key) as (ws, hello), open(out, "wb") as fh:
        started = time.time_ns()
        recording = Recording(fh)
        recording.open_channels(info.cameras)
        log(f"recording session {session_id!r} from {base} to {out} ({info.name} {info.version}, {len(info.cameras)} cameras); Ctrl-C stops")
        log("note: the watch message holds no global ego pose; /tf world -> ego is odometry rebuilt from the "
            "session's cached ego positions (2-D, world = the first recorded frame's ego)")
        recording.stopped = "stopped by an error"
        try:
            recording.stopped = _receive(ws, recording, frames, stop)
        finally:
            recording.finish({
                "url": base, "session_id": session_id, "model": json.dumps(hello.get("model", {})),
                "cameras": ",".join(info.cameras), "started_ns": str(started), "stopped": recording.stopped,
                "world_frame": "odometry from cached_ego (2-D), anchored at the first recorded frame",
            })
    return recording


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", required=True, help="the service, http(s)://host:port (or ws(s)://)")
    parser.add_argument("--session-id", required=True, metavar="ID", help="the session to record")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.mcap", help="the MCAP file to write (replaced if it exists)")
    parser.add_argument("--frames", type=int, default=None, metavar="N", help="stop after N frames (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--api-key", default=None, metavar="KEY", help="the service's api key, sent as ?token= on the watch")


def run(args: argparse.Namespace) -> int:
    if args.frames is not None and args.frames < 1:
        print(f"resworld record: --frames must be at least 1, got {args.frames}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if not out.parent.is_dir():
        print(f"resworld record: --out {out}: the directory {out.parent} does not exist", file=sys.stderr)
        return 2
    stop = threading.Event()
    try:
        with stop_on_signals(stop):
            recording = record(args.url, args.session_id, out, args.frames, args.api_key, stop)
    except RecordError as exc:
        print(f"resworld record: {exc}", file=sys.stderr)
        return 1
    size = out.stat().st_size
    print(f"wrote {out}: {recording.frames} frames, {len(recording.channels)} channels, {size} bytes ({recording.stopped})")
    for topic, count in recording.counts.items():
        print(f"  {topic:<28} {recording.schema_of[topic]:<26} {count} messages")
    closed_early = recording.stopped.startswith("the server")
    return 1 if closed_early else 0
