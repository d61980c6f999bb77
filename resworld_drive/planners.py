"""The methods ``resworld drive`` compares, each a :class:`resworld_drive.types.Planner`.

Served methods (the model under test, reached through the SDK like any client):

* ``model``: the reply's final (FGTR-refined) trajectory;
* ``prior``: the same reply's prior trajectory, so the difference to ``model`` is what
  the refinement is worth in driving;
* ``model_no_ego``: frames sent with the ego status zeroed: what is left when the
  model has to read the motion from the cameras ("Is Ego Status All You Need?",
  Li et al., CVPR 2024).

Sanity baselines (no service):

* ``constant_velocity``: the current speed held along the current heading (NAVSIM's
  constant-velocity agent);
* ``ego_mlp``: the ego-status MLP (AD-MLP; :mod:`resworld_data.ego_mlp`) on the
  CAN-bus matrix built from the episode's own simulated history exactly as the
  service builds it;
* ``reference``: the privileged reference planner (:mod:`resworld_drive.reference`).

Each episode of a served method is one service session (``<episode id>.<method>``),
its frames built by the SDK (:func:`clients.sdk.frame_from_arrays`, PNG images so
the service decodes the rendered pixels exactly). The service is either a URL (one
server, or a fleet behind its router) or an exported model run in this process; both
go through the same :class:`clients.sdk.ResWorldClient`, so both run the same code.
"""

from __future__ import annotations

import logging
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from clients.sdk import IMAGE_FORMATS, APIError, FrameResult, ModelInfo, PlanFrame, ResWorldClient, RetryPolicy, frame_from_arrays
from resworld.geometry import can_bus_matrix, can_bus_row
from resworld_runtime.manifest import CAN_BUS_ROTATION_TEXT
from resworld_drive.types import PLAN_INTERVAL_S, PLAN_STEPS, Planner, PlannerInput, check_plan

log = logging.getLogger(__name__)

SERVICE_METHODS: tuple[str, ...] = ("model", "prior", "model_no_ego")
BASELINE_METHODS: tuple[str, ...] = ("constant_velocity", "ego_mlp", "reference")
METHODS: tuple[str, ...] = SERVICE_METHODS + BASELINE_METHODS
EGO_STATUS_DIMS = 9
IN_PROCESS_URL = "http://in-process"


class DriveServiceError(RuntimeError):
    """The service could not plan a frame (after the retries), or answered another frame."""


# --------------------------------------------------------------------------- the service


@dataclass(frozen=True)
class ServiceTarget:
    """Where the served methods get their plans.

    Args:
        url: a running service or fleet router (``http://host:port``); or
        model_dir: an exported model, served in this process (``service.app.create_app``).
        api_key: sent as ``Authorization: Bearer`` (``url`` only).
        image_format: how frames carry images: ``raw`` (the rendered pixels as they are,
            the default: nothing to encode or decode, and what the model sees is the
            render), ``png`` (lossless as well, smaller on a network) or ``jpeg``.
        timeout_s: per request, seconds.
        retries: how often one frame is re-sent after a router's 502/503/504 or a
            dropped connection (a fleet losing a replica); a re-sent frame that had
            been committed is answered as a replay, so retrying changes no result.
        retry_wait_s: the first wait between tries, doubled per try (capped at 5 s).
        intra_op_threads: onnxruntime threads of the in-process service (0: its default).
    """

    url: str | None = None
    model_dir: Path | None = None
    api_key: str | None = None
    image_format: str = "raw"
    timeout_s: float = 120.0
    retries: int = 8
    retry_wait_s: float = 0.25
    intra_op_threads: int = 0

    def __post_init__(self) -> None:
        if (self.url is None) == (self.model_dir is None):
            raise ValueError("give exactly one of url (a running service) and model_dir (an export served in process)")
        if self.model_dir is not None and not (Path(self.model_dir) / "manifest.json").is_file():
            raise ValueError(f"model_dir: no manifest.json in {self.model_dir} (export a model first: resworld export)")
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {', '.join(IMAGE_FORMATS)}, got {self.image_format!r}")
        if self.timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")
        if self.intra_op_threads < 0:
            raise ValueError(f"intra_op_threads must be >= 0, got {self.intra_op_threads}")


class _AppTransport(httpx.BaseTransport):
    """An httpx transport that hands each request to an app in this process.

    The app runs under starlette's TestClient (its lifespan started, so the engine,
    the session store and the batching worker are those ``resworld serve`` runs); the
    SDK client on top of this transport is the same one that talks to a server.
    """

    def __init__(self, app_client: Any):
        self._app = app_client

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        reply = self._app.send(request)
        # the body is already decoded: drop the headers that describe its encoding on the wire
        headers = [(k, v) for k, v in reply.headers.multi_items() if k.lower() not in ("content-encoding", "content-length")]
        return httpx.Response(reply.status_code, headers=headers, content=reply.content, request=request)


class ServiceConnection:
    """One SDK client to the service, shared by every episode's session (thread-safe).

    Use as a context manager; ``model_info`` is ``GET /v1/model`` once it is ready.
    """

    def __init__(self, target: ServiceTarget, sleep: Callable[[float], None] = time.sleep):
        self.target = target
        self._sleep = sleep
        self._app_client: Any = None
        self.client: ResWorldClient | None = None
        self.model_info: ModelInfo | None = None

    def __enter__(self) -> "ServiceConnection":
        t = self.target
        # The SDK retries what its policy names; a router in front of replicas answers
        # 502/504 while a dead replica is being routed around, as the service's 503.
        retry = RetryPolicy(max_retries=t.retries, backoff_s=t.retry_wait_s, max_wait_s=5.0, statuses=(502, 503, 504))
        # msgpack: images travel as bytes (JSON would carry them as base64, a third larger, encoded and decoded per frame)
        try:
            if t.url is not None:
                self.client = ResWorldClient(t.url, api_key=t.api_key, timeout_s=t.timeout_s, encoding="msgpack", retry=retry,
                                             sleep=self._sleep)
            else:
                self._app_client = _start_app(Path(t.model_dir), t.intra_op_threads)
                self.client = ResWorldClient(
                    IN_PROCESS_URL, timeout_s=t.timeout_s, encoding="msgpack", retry=retry, transport=_AppTransport(self._app_client),
                    sleep=self._sleep,
                )
            self.client.wait_ready(timeout_s=max(60.0, t.timeout_s))
            self.model_info = self.client.model()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self._app_client is not None:
            self._app_client.__exit__(None, None, None)
            self._app_client = None

    @property
    def location(self) -> str:
        return self.target.url if self.target.url is not None else f"in process ({self.target.model_dir})"

    def plan(self, frame: PlanFrame) -> FrameResult:
        """One frame's plan; dropped connections are retried like the router's 502s."""
        assert self.client is not None, "ServiceConnection used outside its with block"
        wait = self.target.retry_wait_s
        for attempt in range(self.target.retries + 1):
            try:
                result = self.client.plan(frame)
            except httpx.TransportError as exc:
                if attempt == self.target.retries:
                    raise DriveServiceError(f"{self.location}: frame at t={frame.timestamp:g} s of session "
                                            f"{frame.session_id!r} failed {attempt + 1} times: {exc!r}") from exc
                log.info("session %s t=%g: %r, re-sending", frame.session_id, frame.timestamp, exc)
                self._sleep(wait)
                wait = min(2 * wait, 5.0)
                continue
            except APIError as exc:
                raise DriveServiceError(f"{self.location}: session {frame.session_id!r} t={frame.timestamp:g} s: {exc}") from exc
            if result.session_id != frame.session_id or result.timestamp != frame.timestamp:
                raise DriveServiceError(
                    f"asked for session {frame.session_id!r} t={frame.timestamp!r}, "
                    f"answered for {result.session_id!r} t={result.timestamp!r}"
                )
            return result
        raise AssertionError("unreachable")

    def end_session(self, session_id: str) -> None:
        """Free the session's history on the service (a failure only costs its idle TTL)."""
        assert self.client is not None, "ServiceConnection used outside its with block"
        try:
            self.client.delete_session(session_id)
        except (APIError, httpx.TransportError) as exc:
            log.warning("could not delete session %s (%s); it expires after the service's idle TTL", session_id, exc)


def _start_app(model_dir: Path, intra_op_threads: int) -> Any:
    """The service app for ``model_dir`` with its lifespan running (starlette TestClient)."""
    from service.app import create_app

    with warnings.catch_warnings():  # starlette's TestClient nags about its httpx transport once, at import
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    return TestClient(create_app(in_process_settings(model_dir, intra_op_threads)), base_url=IN_PROCESS_URL).__enter__()


def in_process_settings(model_dir: Path, intra_op_threads: int) -> Any:
    """The settings of a service the drive runs itself (here, or on its ``--watch`` address)."""
    from service.settings import Settings

    # One frame per batch: a frame's plan then cannot depend on which other episodes'
    # frames shared its onnxruntime batch, so --workers N gives --workers 1's numbers.
    return Settings(model_dir=Path(model_dir), max_batch_size=1, intra_op_threads=intra_op_threads)


def session_id_for(episode_id: str, method: str) -> str:
    """The service session of one episode driven by one method."""
    return f"{episode_id}.{method}"


class ServicePlanner:
    """A served method: one session per episode, one frame per replanning step.

    Args:
        name: the method's name (``model``, ``prior``, ``model_no_ego``).
        connection: the (entered) service connection.
        trajectory: ``final`` or ``prior``, which trajectory of the reply is driven.
        ego_status: False sends zeros in place of the simulated ego status.
    """

    def __init__(self, name: str, connection: ServiceConnection, trajectory: str = "final", ego_status: bool = True):
        if trajectory not in ("final", "prior"):
            raise ValueError(f"trajectory must be 'final' or 'prior', got {trajectory!r}")
        self.name = name
        self.connection = connection
        self.trajectory = trajectory
        self.ego_status = ego_status
        self._session: str | None = None
        self._last_timestamp: float | None = None

    def start(self, episode_id: str) -> None:
        self._session = session_id_for(episode_id, self.name)
        self._last_timestamp = None

    def frame(self, inp: PlannerInput) -> PlanFrame:
        """The request frame of one step, as the SDK builds it from arrays."""
        assert self._session is not None, "plan() before start()"
        status = inp.ego_status if self.ego_status else np.zeros(EGO_STATUS_DIMS)
        return frame_from_arrays(
            self._session,
            inp.timestamp,
            int(inp.command),
            inp.ego_to_global,
            list(inp.camera_names),
            inp.images,
            inp.intrinsics,
            inp.cam_to_ego,
            inp.post_rot,
            inp.post_tran,
            ego_status=status,
            # The first frame restarts the session, so a re-run against the same service
            # starts from nothing instead of being refused as out of order; so does a
            # step whose time does not move on (independent start states, each its own
            # log snippet): the model then sees no history rather than another start's.
            reset=self._last_timestamp is None or inp.timestamp <= self._last_timestamp,
            image_format=self.connection.target.image_format,
        )

    def plan(self, inp: PlannerInput) -> np.ndarray:
        result = self.connection.plan(self.frame(inp))
        self._last_timestamp = float(inp.timestamp)
        waypoints = result.final_waypoints if self.trajectory == "final" else result.prior_waypoints
        return check_plan(np.asarray(waypoints, dtype=np.float64))

    def finish(self) -> None:
        if self._session is not None:
            self.connection.end_session(self._session)
        self._session = None


# --------------------------------------------------------------------------- baselines


class ConstantVelocityPlanner:
    """The current speed held along the current heading for 3 s (NAVSIM's constant-velocity agent).

    Speed is the ego status' forward velocity (index 6); the heading at plan time is
    the planning frame's +y, so the waypoints are ``(0, v t)``.
    """

    name = "constant_velocity"

    def start(self, episode_id: str) -> None:
        pass

    def plan(self, inp: PlannerInput) -> np.ndarray:
        speed = max(0.0, float(inp.ego_status[6]))
        t = PLAN_INTERVAL_S * np.arange(1, PLAN_STEPS + 1)
        return np.stack([np.zeros(PLAN_STEPS), speed * t], axis=1)

    def finish(self) -> None:
        pass


@dataclass(frozen=True)
class CanBusHistory:
    """How the service picks the history rows of the CAN-bus matrix (its manifest's values).

    Args:
        num_frames: T rows, order [t, t-1, ..., t-k].
        spacing_s: the time between them.
        tolerance_s: how far a chosen frame may sit from its target time; with none
            within it the current frame stands in (``service.sessions.select_history``).
        rotation: the ``[3:7]`` convention (``resworld.geometry.can_bus_row``).
        wrap_yaw: wrap the yaw difference (``resworld.geometry.can_bus_matrix``).
    """

    num_frames: int = 3
    spacing_s: float = 0.5
    tolerance_s: float = 0.15
    rotation: str = "quaternion"
    wrap_yaw: bool = True

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {self.num_frames}")
        if self.spacing_s <= 0 or self.tolerance_s < 0:
            raise ValueError(f"spacing_s must be > 0 and tolerance_s >= 0, got {self.spacing_s}, {self.tolerance_s}")

    def matrix(self, rows: list[tuple[float, np.ndarray]], timestamp: float, row: np.ndarray) -> np.ndarray:
        """(T, 18) float32 for the frame at ``timestamp`` with absolute ``row``, from the
        earlier ``rows`` (timestamp, absolute row), oldest first; the service's selection:
        per slot the nearest frame to ``t - j spacing`` within tolerance, ties to the newer."""
        chosen = [row]
        for j in range(1, self.num_frames):
            target = timestamp - j * self.spacing_s
            best, best_err = None, np.inf
            for ts, r in rows:
                err = abs(ts - target)
                if err <= self.tolerance_s + 1e-9 and err <= best_err:
                    best, best_err = r, err
            chosen.append(row if best is None else best)
        return can_bus_matrix(np.stack(chosen), wrap_yaw=self.wrap_yaw)


class EgoMLPPlanner:
    """The ego-status MLP (AD-MLP): CAN-bus matrix and command in, six waypoints out; no cameras.

    ``model`` is a loaded :class:`resworld_data.ego_mlp.EgoMLP` (anything with
    ``plan(can_bus (T, 18), command) -> (6, 2)``); ``history`` says how the rows are
    chosen, as the service chooses them for the camera model.
    """

    name = "ego_mlp"

    def __init__(self, model: Any, history: CanBusHistory):
        self.model = model
        self.history = history
        self._rows: list[tuple[float, np.ndarray]] = []

    def start(self, episode_id: str) -> None:
        self._rows = []

    def plan(self, inp: PlannerInput) -> np.ndarray:
        row = can_bus_row(inp.ego_to_global, inp.ego_status, rotation=self.history.rotation)
        can_bus = self.history.matrix(self._rows, inp.timestamp, row)
        self._rows.append((float(inp.timestamp), row))
        horizon = (self.history.num_frames - 1) * self.history.spacing_s + self.history.tolerance_s
        self._rows = [(ts, r) for ts, r in self._rows if ts >= inp.timestamp - horizon - 1e-9]
        return check_plan(self.model.plan(can_bus, int(inp.command)))

    def finish(self) -> None:
        self._rows = []


# --------------------------------------------------------------------------- building the methods


@dataclass
class PlannerFactory:
    """Builds a fresh planner per method (one per worker thread: planners keep episode state).

    Args:
        connection: the entered service connection (needed by the served methods).
        ego_mlp_path: the EgoMLP weights (None: ``ego_mlp.default_weights_path()``).
    """

    connection: ServiceConnection | None = None
    ego_mlp_path: Path | None = None
    _ego_mlp: Any = field(default=None, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def make(self, method: str) -> Planner:
        if method not in METHODS:
            raise ValueError(f"methods: unknown method {method!r}; choose from {', '.join(METHODS)}")
        if method in SERVICE_METHODS:
            if self.connection is None:
                raise ValueError(f"method {method!r} needs the service: give --url or --model-dir")
            if method == "model":
                return ServicePlanner("model", self.connection)
            if method == "prior":
                return ServicePlanner("prior", self.connection, trajectory="prior")
            return ServicePlanner("model_no_ego", self.connection, ego_status=False)
        if method == "constant_velocity":
            return ConstantVelocityPlanner()
        if method == "ego_mlp":
            return EgoMLPPlanner(self._load_ego_mlp(), self.can_bus_history())
        from resworld_drive.reference import ReferencePlanner

        return ReferencePlanner()

    def prepare(self, methods: tuple[str, ...]) -> None:
        """Load what ``methods`` need once, before any episode (so a missing file fails first)."""
        for method in methods:
            if method == "ego_mlp":
                self._load_ego_mlp()

    def can_bus_history(self) -> CanBusHistory:
        """The service's history rule: from the served model's manifest when there is one."""
        info = self.connection.model_info if self.connection is not None else None
        if info is None:
            return CanBusHistory()
        # GET /v1/model states the conventions as the manifest's texts; read them back
        by_text = {text: name for name, text in CAN_BUS_ROTATION_TEXT.items()}
        rotation = by_text.get(info.conventions.get("can_bus_rotation", ""), "quaternion")
        wrap = "not wrapped" not in info.conventions.get("can_bus_yaw_difference", "")
        return CanBusHistory(info.num_frames, info.history_spacing_s, info.history_tolerance_s, rotation, wrap)

    def _load_ego_mlp(self) -> Any:
        with self._lock:  # loaded once, shared read-only by every worker's planner
            if self._ego_mlp is None:
                from resworld_data.ego_mlp import EgoMLP, default_weights_path

                self._ego_mlp = EgoMLP.load(self.ego_mlp_path or default_weights_path())
            return self._ego_mlp


def parse_methods(text: str) -> tuple[str, ...]:
    """``a,b,c`` -> the methods, each known, none twice, in the given order."""
    names = tuple(m.strip() for m in text.split(",") if m.strip())
    if not names:
        raise ValueError("methods: give at least one method")
    unknown = [m for m in names if m not in METHODS]
    if unknown:
        raise ValueError(f"methods: unknown {', '.join(map(repr, unknown))}; choose from {', '.join(METHODS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"methods: {text!r} names a method twice")
    return names
