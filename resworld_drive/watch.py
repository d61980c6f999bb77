"""``resworld drive --watch``: a closed-loop episode live in the viewer page, with the scene around it.

The viewer page (``service/viewer/static``, ``docs/viewer.md``) follows a service
session through ``WS /v1/sessions/{id}/watch``: the model's plan, modes, history, BEV
heatmap, cameras. A drive episode adds what only the simulator knows, the *scene*:
the lanes around the ego, the other agents now, the episode's route, the privileged
reference planner's path from the current state, the ego's driven path so far and the
running scores. Each replanning step becomes one :class:`SceneFrame`, in the planning
frame of the ego at that step (x right, y forward, metres: the frame of the plan and of
the page; ``docs/conventions.md``), published on ``WS /v1/scenes/{key}`` with ``key`` =
``<episode id>.<method>`` (the service session of a served method,
``planners.session_id_for``). The page, given ``?scene=``, draws the scene under the
plan and matches scenes to frames by timestamp (the frame's and the scene's are the
planner input's), so pausing and scrubbing move both.

Where the page comes from (the page reads its watch, ``/v1/model`` and ``/v1/sessions``
from its own origin, and its Content-Security-Policy allows websockets elsewhere):

* ``--model-dir``: the drive serves the in-process service app itself on the
  ``--watch`` address (uvicorn in a thread) with the scene route added; its SDK client
  plans through that server over loopback, so the page, the watch and the scenes share
  one origin (``http://HOST:PORT/viewer?session_id=K&scene=/v1/scenes/K``);
* ``--url``: the page is the service's own ``/viewer``; the drive serves only the scene
  route on the ``--watch`` address, and the page opens it cross-origin
  (``URL/viewer?session_id=K&scene=ws://HOST:PORT/v1/scenes/K``).
* baselines alone (no service): the drive's server serves the page too, for the scene
  alone (``http://HOST:PORT/viewer?scene=/v1/scenes/K``).

Publishing never waits on a watcher: each one has a bounded queue that drops its
oldest message when full, counted (``dropped_scenes``), as the service's watch does.
Building a scene costs the drive thread the reference planner's proposals (its path and
the step's PDM normaliser come from one set) and the closed-loop score so far; it is
only done while someone watches the episode or it is being recorded.
"""

from __future__ import annotations

import asyncio
import collections
import json
import math
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from fastapi import WebSocket, WebSocketDisconnect
from pydantic import BaseModel, Field

from resworld.commands import COMMANDS
from service.schemas import SESSION_ID_MAX_LENGTH, SESSION_ID_PATTERN

from . import scoring
from .episode import EpisodeResult, PlanStep, privileged_view
from .reference import ReferenceParams, choose, forecast, make_proposals
from .scoring import KIND_PEDESTRIAN, KIND_STATIC, KIND_VEHICLE, PENALTIES
from .types import PLAN_HORIZON_S
from .vehicle import CONTROL_DT_S, ego_trajectory, simulate_plan
from .world import agent_tracks

SCENE_PATH = "/v1/scenes/{key}"
LAYERS: tuple[str, ...] = ("lanes", "agents", "route", "reference", "driven")
AGENT_KINDS = {KIND_VEHICLE: "vehicle", KIND_PEDESTRIAN: "pedestrian", KIND_STATIC: "static"}
_KEY = re.compile(SESSION_ID_PATTERN.removesuffix("$") + r"\Z")


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class SceneConfig:
    """What a scene holds.

    Args:
        x_range_m, y_range_m: the crop around the ego, planning frame (x right, y
            forward), metres; wider than the page's panel (x -17 ... 17, y -30 ... 34)
            so that a recording viewed from further out still shows the road.
        lane_step_m: spacing of the lane lines' points, metres.
        pdm: compute the step's PDM sub-scores (the plan simulated from the current
            state against the agents forecast at constant velocity, EP normalised by
            the reference proposals against the same forecast).
        reference: the reference planner's proposal set.
    """

    x_range_m: tuple[float, float] = (-30.0, 30.0)
    y_range_m: tuple[float, float] = (-40.0, 50.0)
    lane_step_m: float = 1.0
    pdm: bool = True
    reference: ReferenceParams = field(default_factory=ReferenceParams)

    def __post_init__(self) -> None:
        for name in ("x_range_m", "y_range_m"):
            lo, hi = getattr(self, name)
            if not lo < 0.0 < hi:
                raise ValueError(f"SceneConfig.{name} must contain the ego (lo < 0 < hi), got {(lo, hi)}")
        if not self.lane_step_m > 0:
            raise ValueError(f"SceneConfig.lane_step_m must be positive, got {self.lane_step_m}")


# --------------------------------------------------------------------------- the running scores


class StepPdm(BaseModel):
    """The step's plan scored like NAVSIM's PDM from the current state (forecast agents)."""

    nc: float
    dac: float
    ttc: float
    ep: float
    comfort: float
    pdms: float


class RunningScores(BaseModel):
    """An episode's scores so far (the closed-loop score of the states driven until now)."""

    step: int = Field(description="replanning step, 0-based")
    time_s: float = Field(description="episode time, seconds")
    route_completion: float = Field(description="Bench2Drive route completion so far, 0 ... 1")
    progress_m: float = Field(description="route progress so far, metres")
    route_length_m: float
    driving_score: float = Field(description="route completion so far x the penalties so far")
    penalty: float = Field(description="product of the infractions' penalties so far")
    infractions: dict[str, int] = Field(description="infractions so far, by kind (every kind, zeros included)")
    speed_mps: float
    command: str
    latency_ms: float = Field(description="this step's planner call")
    mean_latency_ms: float = Field(description="the episode's planner calls so far")
    budget_ms: float
    budget_misses: int = Field(description="planner calls over the budget so far")
    pdm: StepPdm | None = Field(None, description="the step's PDM sub-scores (None: not computed)")
    end_reason: str | None = Field(None, description="completed, timeout, off_route, blocked once the episode ended")


# --------------------------------------------------------------------------- one step's scene


@dataclass(frozen=True, eq=False)
class SceneFrame:
    """One replanning step's scene, planning frame of the ego then (x right, y forward, metres).

    ``pose`` (x, y, heading) is the simulator's true rear-axle pose in the world frame;
    ``lane_lines`` and ``lane_centres`` polylines (each (K, 2)) of the lane boundaries
    (road edges, lane dividers, the centre line) and of the lanes' centres;
    ``route`` polylines of the episode route inside the crop; ``agents`` (A, 5)
    ``[x, y, length, width, yaw]`` with yaw counter-clockwise from planning +x (so
    pi/2 is straight ahead), ``agent_kind`` (A,) int8, ``agent_speed`` (A,) m/s;
    ``reference`` (6, 2) the reference planner's plan from this state; ``plan`` (6, 2)
    the planner's; ``driven`` (K, 2) the ego's rear axle from the start to now.
    """

    key: str
    episode_id: str
    method: str
    session_id: str | None
    step: int
    timestamp: float
    pose: tuple[float, float, float]
    lane_lines: list[np.ndarray]
    lane_centres: list[np.ndarray]
    route: list[np.ndarray]
    agents: np.ndarray
    agent_kind: np.ndarray
    agent_speed: np.ndarray
    reference: np.ndarray
    plan: np.ndarray
    driven: np.ndarray
    scores: RunningScores

    def agent_corners(self) -> np.ndarray:
        """(A, 4, 2) front-left, front-right, rear-right, rear-left corners."""
        x, y, length, width, yaw = (self.agents[:, i] for i in range(5))
        f = np.stack([np.cos(yaw), np.sin(yaw)], axis=1) * (length / 2)[:, None]
        left = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1) * (width / 2)[:, None]
        c = np.stack([x, y], axis=1)
        return np.stack([c + f + left, c + f - left, c - f - left, c - f + left], axis=1)

    def message(self) -> dict[str, Any]:
        """The ``{"type": "scene"}`` message (``docs/api.md``, "Scenes of a drive episode")."""

        def pts(a: np.ndarray) -> list[list[float]]:
            return np.round(np.asarray(a, dtype=np.float64), 2).tolist()

        corners = self.agent_corners()
        return {
            "type": "scene",
            "key": self.key,
            "episode_id": self.episode_id,
            "method": self.method,
            "session_id": self.session_id,
            "step": self.step,
            "timestamp": self.timestamp,
            "pose": {"x": self.pose[0], "y": self.pose[1], "heading": self.pose[2]},
            "lanes": {"lines": [pts(p) for p in self.lane_lines], "centres": [pts(p) for p in self.lane_centres]},
            "route": [pts(p) for p in self.route],
            "agents": [
                {"kind": AGENT_KINDS[int(k)], "xy": pts(a[:2]), "length": round(float(a[2]), 2), "width": round(float(a[3]), 2),
                 "yaw": round(float(a[4]), 4), "speed": round(float(v), 2), "corners": pts(c)}
                for a, k, v, c in zip(self.agents, self.agent_kind, self.agent_speed, corners)
            ],
            "reference": pts(self.reference),
            "plan": pts(self.plan),
            "driven": pts(self.driven),
            "scores": self.scores.model_dump(mode="json"),
        }


def to_planning(pose: tuple[float, float, float], xy: np.ndarray) -> np.ndarray:
    """World points (..., 2) into the planning frame of the ego at ``pose`` (rear axle x, y, heading)."""
    x0, y0, h = pose
    c, s = math.cos(h), math.sin(h)
    d = np.asarray(xy, dtype=np.float64) - (x0, y0)
    ego_x = c * d[..., 0] + s * d[..., 1]
    ego_y = -s * d[..., 0] + c * d[..., 1]
    return np.stack([-ego_y, ego_x], axis=-1)  # (x right, y forward) = (-y, x)_ego


def crop(polylines: Sequence[np.ndarray], x_range: tuple[float, float], y_range: tuple[float, float]) -> list[np.ndarray]:
    """The runs of consecutive points inside the box (a line leaving and re-entering becomes two)."""
    out = []
    for line in polylines:
        inside = ((line[:, 0] >= x_range[0]) & (line[:, 0] <= x_range[1])
                  & (line[:, 1] >= y_range[0]) & (line[:, 1] <= y_range[1]))
        if not inside.any():
            continue
        edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a >= 2:
                out.append(line[a:b])
    return out


def lane_lines(road_map: Any, step_m: float = 1.0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """World polylines of every road: boundaries (edges, dividers, centre line) and lane centres.

    Two lanes per direction (``world.lane_polygons``): the boundaries lie at lateral
    offsets 0, +-1 and +-2 lane widths from the road's centre line, the lane centres at
    +-0.5 and +-1.5, from stop line to stop line.
    """
    lw = road_map.lane_width
    lines, centres = [], []
    for e in road_map.edges:
        ua, ub = e.u0 + road_map.stop_line, e.u1 - road_map.stop_line
        u = np.linspace(ua, ub, max(int(np.ceil((ub - ua) / step_m)) + 1, 2))
        for k in (-2, -1, 0, 1, 2):
            lines.append(np.asarray(e.point(u, np.full(u.shape, k * lw)), dtype=np.float64))
        for k in (-1.5, -0.5, 0.5, 1.5):
            centres.append(np.asarray(e.point(u, np.full(u.shape, k * lw)), dtype=np.float64))
    return lines, centres


class SceneBuilder:
    """The scenes of one episode driven by one method (the world's lane lines built once)."""

    def __init__(self, key: str, episode_id: str, method: str, session_id: str | None, config: SceneConfig = SceneConfig()):
        self.key = key
        self.episode_id = episode_id
        self.method = method
        self.session_id = session_id
        self.config = config
        self._lanes: tuple[list[np.ndarray], list[np.ndarray]] | None = None
        self._latencies: list[float] = []

    def note(self, step: PlanStep) -> None:
        """Every step's planner latency, built or not (the running mean and misses count them all)."""
        self._latencies.append(step.latency_s)

    def scores(self, step: PlanStep, pdm: StepPdm | None) -> RunningScores:
        """The closed-loop score of the states driven so far (``scoring.score_closed_loop``)."""
        world, vehicle = step.world, step.vehicle
        latencies = np.array(self._latencies)
        counts = {kind: 0 for kind in PENALTIES}
        rc = progress = ds = 0.0
        penalty = 1.0
        if len(step.states) >= 2:
            times = np.arange(len(step.states)) * CONTROL_DT_S  # the loop's 10 Hz states
            ego = ego_trajectory(list(step.states), vehicle, times)
            agents = agent_tracks(np.stack(step.boxes), np.stack(step.speeds), step.traffic.kind, ego.xy)
            closed = scoring.score_closed_loop(ego, agents, world.map_view(), world.signals(step.traffic.signal_time(times)),
                                               world.route.length)
            rc, progress, ds, penalty, counts = (closed.route_completion, closed.progress_m, closed.driving_score,
                                                 closed.penalty, closed.counts())
        return RunningScores(
            step=step.inp.step, time_s=step.t, route_completion=rc, progress_m=progress, route_length_m=world.route.length,
            driving_score=ds, penalty=penalty, infractions=counts, speed_mps=step.state.speed, command=COMMANDS[step.inp.command],
            latency_ms=1e3 * step.latency_s, mean_latency_ms=1e3 * float(latencies.mean()), budget_ms=1e3 * step.budget_s,
            budget_misses=int(np.sum(latencies > step.budget_s)), pdm=pdm,
        )

    def build(self, step: PlanStep) -> SceneFrame:
        """The scene of one replanning step."""
        cfg, world, state = self.config, step.world, step.state
        if self._lanes is None:
            self._lanes = lane_lines(world.scene.road_map, cfg.lane_step_m)
        pose = (state.x, state.y, state.heading)
        xr, yr = cfg.x_range_m, cfg.y_range_m
        lines = crop([to_planning(pose, p) for p in self._lanes[0]], xr, yr)
        centres = crop([to_planning(pose, p) for p in self._lanes[1]], xr, yr)
        route = crop([to_planning(pose, world.route.xy)], xr, yr)

        view = privileged_view(world, step.traffic, state, step.t, step.route_s)
        boxes = view.agent_boxes
        centre = to_planning(pose, boxes[:, :2])
        # a box is kept while any of it may reach into the crop
        reach = 0.5 * np.hypot(boxes[:, 2], boxes[:, 3])
        keep = ((centre[:, 0] >= xr[0] - reach) & (centre[:, 0] <= xr[1] + reach)
                & (centre[:, 1] >= yr[0] - reach) & (centre[:, 1] <= yr[1] + reach)
                & np.isfinite(boxes).all(axis=1) & np.isfinite(view.agent_speed))  # an agent not in the world now is NaN
        yaw = np.angle(np.exp(1j * (boxes[:, 4] - state.heading + math.pi / 2)))  # planning = ego rotated +90 deg
        agents = np.column_stack([centre, boxes[:, 2:4], yaw])[keep]

        reference, pdm = self._reference(step, view)
        driven = to_planning(pose, np.array([[s.x, s.y] for s in step.states]))
        return SceneFrame(
            key=self.key, episode_id=self.episode_id, method=self.method, session_id=self.session_id, step=step.inp.step,
            timestamp=float(step.inp.timestamp), pose=pose, lane_lines=lines, lane_centres=centres, route=route,
            agents=agents, agent_kind=view.agent_kind[keep], agent_speed=view.agent_speed[keep], reference=reference,
            plan=np.asarray(step.plan, dtype=np.float64), driven=driven, scores=self.scores(step, pdm),
        )

    def _reference(self, step: PlanStep, view: Any) -> tuple[np.ndarray, StepPdm | None]:
        """The reference planner's plan from this state and, with ``config.pdm``, the step's PDM sub-scores.

        The plan is ``ReferencePlanner.plan``'s choice (its proposals scored against the
        constant-velocity forecast); the same proposals and forecast then give EP's
        normaliser for the step's plan, simulated from the state as NAVSIM simulates one
        (``reference_progress_from`` on these proposals), so they are made once.
        """
        params, vehicle = self.config.reference, step.vehicle
        proposals = make_proposals(view, params, vehicle, step.tracker)
        agents = forecast(view, len(proposals[0].states), range_m=params.agent_range_m)
        paths = [ego_trajectory(p.states, vehicle) for p in proposals]
        results = [scoring.score_pdm(path, agents, view.map_view, 0.0, view.route_s) for path in paths]
        reference = proposals[choose(proposals, results, params.progress_tie_m)].plan.copy()
        if not self.config.pdm:
            return reference, None
        normaliser = scoring.reference_progress(paths, agents, view.map_view, view.route_s)
        states = simulate_plan(step.state, step.plan, PLAN_HORIZON_S, vehicle, step.tracker)
        r = scoring.score_pdm(ego_trajectory(states, vehicle), agents, view.map_view, normaliser, view.route_s)
        return reference, StepPdm(nc=r.nc, dac=r.dac, ttc=r.ttc, ep=r.ep, comfort=r.comfort, pdms=r.pdms)


# --------------------------------------------------------------------------- the hub


class SceneRefused(Exception):
    """A scene watcher the hub will not take (bad key, too many watchers)."""


class SceneWatcher:
    """One scene socket: a bounded queue (drop oldest, counted) filled from the driving threads."""

    def __init__(self, key: str, capacity: int, loop: asyncio.AbstractEventLoop):
        assert capacity >= 1, "a scene watcher queue holds at least one message"
        self.key = key
        self.capacity = capacity
        self.dropped = 0
        self._loop = loop
        self._lock = threading.Lock()
        self._items: collections.deque[str] = collections.deque()
        self._ready = asyncio.Event()
        self._closed = False

    def _wake(self) -> None:
        try:
            self._loop.call_soon_threadsafe(self._ready.set)
        except RuntimeError:  # the server's loop has closed: nobody reads this queue any more
            pass

    def close(self) -> None:
        """No more messages: ``next`` returns None once the queue is empty (the drive is stopping)."""
        with self._lock:
            self._closed = True
        self._wake()

    def offer(self, text: str) -> None:
        """Queue without waiting (any thread); when full, the oldest message goes."""
        with self._lock:
            if len(self._items) >= self.capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(text)
        self._wake()

    async def next(self) -> tuple[str, int] | None:
        """The oldest queued message and the drops so far (on the server's loop); None once closed."""
        while True:
            with self._lock:
                if self._items:
                    return self._items.popleft(), self.dropped
                if self._closed:
                    return None
                self._ready.clear()
            await self._ready.wait()


@dataclass(frozen=True)
class SceneEntry:
    """A key the drive announced: which episode, method and service session."""

    key: str
    episode_id: str
    method: str
    session_id: str | None


class SceneHub:
    """Scene watchers by key, fed from the driving threads without waiting.

    Args:
        queue_messages: scenes a watcher may fall behind before its oldest are dropped.
        max_watchers: scene sockets at once.
    """

    def __init__(self, queue_messages: int = 16, max_watchers: int = 64):
        if queue_messages < 1 or max_watchers < 1:
            raise ValueError(f"queue_messages and max_watchers must be >= 1, got {queue_messages}, {max_watchers}")
        self.queue_messages = queue_messages
        self.max_watchers = max_watchers
        self._lock = threading.Lock()
        self._entries: dict[str, SceneEntry] = {}
        self._watchers: dict[str, list[SceneWatcher]] = {}
        self._replay: dict[str, dict[str, str]] = {}  # key -> the latest message of each type

    def announce(self, entry: SceneEntry) -> None:
        with self._lock:
            self._entries[entry.key] = entry

    def watching(self, key: str) -> bool:
        with self._lock:
            return bool(self._watchers.get(key))

    def hello(self, key: str) -> dict[str, Any]:
        """What a new watcher is told first: the key's episode, its methods' keys, the run's episodes."""
        with self._lock:
            entry = self._entries.get(key)
            siblings = [] if entry is None else [
                {"method": e.method, "key": e.key, "session_id": e.session_id}
                for e in self._entries.values() if e.episode_id == entry.episode_id
            ]
            # per episode of the run, the key of the same method (else its first)
            episodes: dict[str, SceneEntry] = {}
            for e in self._entries.values():
                if e.episode_id not in episodes or (entry is not None and e.method == entry.method):
                    episodes[e.episode_id] = e
        return {
            "type": "hello", "key": key, "known": entry is not None,
            "episode_id": None if entry is None else entry.episode_id,
            "method": None if entry is None else entry.method,
            "session_id": None if entry is None else entry.session_id,
            "methods": siblings, "layers": list(LAYERS),
            "episodes": [{"episode_id": e.episode_id, "method": e.method, "key": e.key, "session_id": e.session_id}
                         for e in episodes.values()],
        }

    def open(self, key: str, loop: asyncio.AbstractEventLoop) -> tuple[SceneWatcher, list[str]]:
        """A new watcher of ``key`` and what it is sent first: the key's latest scene and its end, if any."""
        if len(key) > SESSION_ID_MAX_LENGTH or not _KEY.match(key):
            raise SceneRefused(f"key must be an episode id and method as <episode id>.<method>, got {key[:80]!r}")
        with self._lock:
            if sum(len(w) for w in self._watchers.values()) >= self.max_watchers:
                raise SceneRefused(f"the scene watcher limit ({self.max_watchers}) is reached; retry later")
            watcher = SceneWatcher(key, self.queue_messages, loop)
            self._watchers.setdefault(key, []).append(watcher)
            return watcher, list(self._replay.get(key, {}).values())

    def close(self, watcher: SceneWatcher) -> None:
        with self._lock:
            group = self._watchers.get(watcher.key, [])
            if watcher in group:
                group.remove(watcher)
            if not group:
                self._watchers.pop(watcher.key, None)

    def shutdown(self) -> None:
        """Close every watcher's stream (their sockets close with 1001, going away)."""
        with self._lock:
            watchers = [w for group in self._watchers.values() for w in group]
        for w in watchers:
            w.close()

    def publish(self, key: str, message: dict[str, Any]) -> int:
        """Offer one message to ``key``'s watchers (never waits); returns how many got it."""
        text = json.dumps(message, separators=(",", ":"), allow_nan=False)
        with self._lock:
            self._replay.setdefault(key, {})[message["type"]] = text
            watchers = list(self._watchers.get(key, ()))
        for w in watchers:
            w.offer(text)
        return len(watchers)


def add_scene_routes(app: Any, hub: SceneHub) -> None:
    """``WS /v1/scenes/{key}`` on a FastAPI app (the drive's own, or the in-process service's)."""

    async def scenes(websocket: WebSocket, key: str) -> None:
        await websocket.accept()
        try:
            watcher, replay = hub.open(key, asyncio.get_running_loop())
        except SceneRefused as exc:
            await websocket.send_json({"error": {"code": "scene_refused", "message": str(exc), "field": "key"}})
            await websocket.close(code=1008)
            return
        try:
            await websocket.send_json(hub.hello(key))
            for text in replay:
                await websocket.send_text(_with_dropped(text, 0))
            while True:
                item = await watcher.next()
                if item is None:
                    await websocket.close(code=1001)
                    return
                await websocket.send_text(_with_dropped(*item))
        except (WebSocketDisconnect, RuntimeError):  # the page went away
            pass
        finally:
            hub.close(watcher)

    app.add_api_websocket_route(SCENE_PATH, scenes)


def _with_dropped(text: str, dropped: int) -> str:
    # the shared text ends with "}": splice the per-watcher count in instead of re-encoding
    return f'{text[:-1]},"dropped_scenes":{int(dropped)}}}'


def scene_app(hub: SceneHub) -> Any:
    """The drive's own small app when it serves no model: the scene route, and the viewer page for
    runs of baselines alone (with ``--url`` the page is the service's, which also has the watch)."""
    from fastapi import FastAPI

    from service.viewer import viewer_router

    app = FastAPI(title="resworld drive scenes", docs_url=None, redoc_url=None, openapi_url=None)
    app.include_router(viewer_router())
    add_scene_routes(app, hub)
    return app


# --------------------------------------------------------------------------- the server


@dataclass(frozen=True)
class WatchAddress:
    """``--watch [HOST:]PORT``: where the drive serves (loopback unless a host is given; port 0: any free one)."""

    host: str = "127.0.0.1"
    port: int = 8765

    @classmethod
    def parse(cls, text: str) -> "WatchAddress":
        host, sep, port = text.rpartition(":")
        if not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"--watch must be [HOST:]PORT with PORT 0 ... 65535, got {text!r}")
        host = host.strip("[]") if sep else "127.0.0.1"
        if not host:
            raise ValueError(f"--watch must be [HOST:]PORT, got {text!r} (no host before the colon)")
        return cls(host=host, port=int(port))


class WatchServer:
    """An ASGI app served by uvicorn on a thread of this process, for the length of a ``with`` block."""

    def __init__(self, app: Any, address: WatchAddress, options: dict[str, Any] | None = None,
                 start_timeout_s: float = 120.0):
        import uvicorn

        self.address = address
        self.start_timeout_s = start_timeout_s
        # options: the service's own (service.cli.uvicorn_options) when the app is the service
        kwargs = {"log_level": "warning", "lifespan": "on", **(options or {}), "host": address.host, "port": address.port}
        self._server = uvicorn.Server(uvicorn.Config(app, **kwargs))
        self._thread = threading.Thread(target=self._server.run, name="resworld-drive-watch", daemon=True)
        self.port = address.port

    def __enter__(self) -> "WatchServer":
        self._thread.start()
        waited = 0.0
        while not self._server.started:
            if not self._thread.is_alive():
                raise OSError(f"the watch server could not start on {self.address.host}:{self.address.port} "
                              "(address in use? see the log above)")
            if waited >= self.start_timeout_s:
                self.__exit__(None, None, None)
                raise TimeoutError(f"the watch server did not start within {self.start_timeout_s:g} s")
            self._thread.join(0.05)
            waited += 0.05
        self.port = int(self._server.servers[0].sockets[0].getsockname()[1])
        return self

    def __exit__(self, *exc: Any) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=30.0)

    @property
    def host(self) -> str:
        """A host name a browser can use (the machine's name for a wildcard bind)."""
        return socket.gethostname() if self.address.host in ("0.0.0.0", "::") else self.address.host

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"


def viewer_url(page_base: str, key: str, session_id: str | None, scene_base: str | None, token: str | None = None) -> str:
    """The page for one key: ``page_base/viewer`` with the session (served methods) and the scene socket.

    ``scene_base`` None: the scene route is on the page's own origin (a path is given).
    """
    from urllib.parse import quote, urlencode

    path = SCENE_PATH.format(key=quote(key, safe=""))
    if scene_base is None:
        scene = path
    else:
        scene = ("wss://" + scene_base[len("https://"):] if scene_base.startswith("https://")
                 else "ws://" + scene_base.removeprefix("http://")) + path
    query = {"session_id": session_id} if session_id is not None else {}
    query["scene"] = scene
    if token:
        query["token"] = token
    return f"{page_base.rstrip('/')}/viewer?{urlencode(query)}"


# --------------------------------------------------------------------------- the observer


class SceneSink(Protocol):
    """Something a built scene goes to besides the page (a recording)."""

    def write(self, step: PlanStep, scene: SceneFrame) -> None: ...

    def finish(self, result: EpisodeResult | None, scores: RunningScores | None) -> None: ...


class SceneTap:
    """The :class:`episode.EpisodeObserver` of one episode and method: builds each step's scene
    (only while someone watches or records) and hands it to the hub and the sinks."""

    def __init__(self, builder: SceneBuilder, hub: SceneHub | None = None, sinks: Sequence[SceneSink] = (),
                 pace: "Pacer | None" = None):
        self.builder = builder
        self.hub = hub
        self.sinks = list(sinks)
        self.pace = pace
        self.last: SceneFrame | None = None
        self._finished = False

    def on_plan(self, step: PlanStep) -> None:
        key = self.builder.key
        self.builder.note(step)
        watched = self.hub is not None and self.hub.watching(key)
        if self.pace is not None:
            self.pace.wait(step.t if watched else None)
        if not self.sinks and not watched:
            return
        scene = self.builder.build(step)
        self.last = scene
        if self.hub is not None:
            self.hub.publish(key, scene.message())
        for sink in self.sinks:
            sink.write(step, scene)

    def on_end(self, result: EpisodeResult) -> None:
        scores = None if self.last is None else self.last.scores.model_copy(update={"end_reason": result.end_reason})
        if self.hub is not None:
            self.hub.publish(self.builder.key, {"type": "end", "key": self.builder.key, "end_reason": result.end_reason,
                                                "route_completion": result.route_completion,
                                                "scores": None if scores is None else scores.model_dump(mode="json")})
        self.close(result, scores)

    def close(self, result: EpisodeResult | None = None, scores: RunningScores | None = None) -> None:
        """Finish the sinks (idempotent; an episode that raised finishes them with no result)."""
        if self._finished:
            return
        self._finished = True
        for sink in self.sinks:
            sink.finish(result, scores)


class Pacer:
    """Holds a watched episode to ``speed`` x wall-clock time, so a page shows it as it would happen.

    The drive simulates faster than real time; while a page watches an episode, each
    replanning step waits until ``(t - t0) / speed`` seconds of wall time have passed since
    the first watched step (``t0``). An unwatched step resets the anchor and never waits.
    """

    def __init__(self, speed: float, clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        if not speed > 0:
            raise ValueError(f"watch speed must be > 0, got {speed}")
        self.speed, self.clock, self.sleep = speed, clock, sleep
        self._anchor: tuple[float, float] | None = None  # (episode time, wall time) of the first watched step

    def wait(self, t: float | None) -> None:
        """Before the step at episode time ``t`` (None: the step is not watched)."""
        if t is None:
            self._anchor = None
            return
        now = self.clock()
        if self._anchor is None:
            self._anchor = (t, now)
            return
        due = self._anchor[1] + (t - self._anchor[0]) / self.speed
        if due > now:
            self.sleep(due - now)


class DriveTaps:
    """The observers of a run, one per episode and method (``cli.run_drive``'s ``observe``).

    Args:
        hub: where the page's scenes go (``--watch``), or None.
        sink: makes the recording of one key (``--record``), or None.
        url: the page of one key, printed when its episode starts (``--watch``), or None.
        say: where that line goes.
        config: what a scene holds.
        speed: a watched episode runs at this many times wall-clock speed (0: as fast as it computes).
    """

    def __init__(self, hub: SceneHub | None = None, sink: Callable[[SceneEntry], SceneSink] | None = None,
                 url: Callable[[SceneEntry], str] | None = None, say: Callable[[str], None] = print,
                 config: SceneConfig = SceneConfig(), speed: float = 0.0):
        self.speed = speed
        self.hub = hub
        self.sink = sink
        self.url = url
        self.say = say
        self.config = config
        self._entries: dict[str, SceneEntry] = {}
        self._announced: set[str] = set()
        self._lock = threading.Lock()

    def announce(self, entries: Sequence[SceneEntry]) -> None:
        """Every key of the run, before it drives (a page's hello lists its episode's methods)."""
        for e in entries:
            self._entries[e.key] = e
            if self.hub is not None:
                self.hub.announce(e)

    def __call__(self, episode_id: str, method: str) -> SceneTap:
        entry = next((e for e in self._entries.values() if e.episode_id == episode_id and e.method == method), None)
        if entry is None:
            raise ValueError(f"episode {episode_id!r} method {method!r} was not announced")
        with self._lock:
            first = episode_id not in self._announced
            self._announced.add(episode_id)
        if first and self.url is not None:
            self.say(f"watch: episode {episode_id} ({method} first): {self.url(entry)}")
        sinks = [] if self.sink is None else [self.sink(entry)]
        pace = Pacer(self.speed) if (self.speed > 0 and self.hub is not None) else None
        return SceneTap(SceneBuilder(entry.key, entry.episode_id, entry.method, entry.session_id, self.config),
                        self.hub, sinks, pace)

__all__ = [
    "LAYERS", "SCENE_PATH", "DriveTaps", "Pacer", "RunningScores", "SceneBuilder", "SceneConfig", "SceneFrame", "SceneHub", "SceneEntry",
    "SceneRefused", "SceneSink", "SceneTap", "StepPdm", "WatchAddress", "WatchServer", "add_scene_routes", "crop",
    "lane_lines", "scene_app", "to_planning", "viewer_url",
]
