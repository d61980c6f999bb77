"""The closed loop: a planner drives the simulated ego through one episode of the world.

``run_episode`` steps the ego's kinematic bicycle at 10 Hz (``vehicle.py``). Every
0.5 s (the model's keyframe rate; world ticks 0, 6, 12, ... after the start tick, so
the cameras see the world exactly at its 12 Hz ticks) it renders the six cameras from
the *simulated* pose, builds the :class:`PlannerInput` from the simulated state (pose,
ego status, the route's command; never the log) and asks the planner for a plan, timing
the call with an injectable clock against a budget (nuPlan's 1 s; an overrun is
counted, not cut short, so the result stays deterministic). Between replans the LQR
tracker follows the latest plan. Agents are the logged traffic or the world's reactive
IDM traffic (``world.MODES``).

An episode ends at the first of:

* ``completed``: the ego's box centre projects onto the last 0.5 m of the route;
* ``timeout``: ``EpisodeSpec.timeout_s`` of episode time has passed;
* ``off_route``: the box centre is more than ``off_route_m`` (15 m) from the route,
  beyond where any lane of the route's road is (Bench2Drive ends a route that the
  agent has left; 30 m at CARLA's scale);
* ``blocked``: the ego has stood still (below 0.1 m/s) for ``blocked_s`` (45 s: longer
  than the longest red phase plus a queue; Bench2Drive's blocked-agent rule).

``pdm_start_states`` and ``run_pdm`` are NAVSIM's open-loop-with-simulation protocol
on the same world: from the logged ego at every keyframe after 1 s of history, one
plan is simulated for its horizon (3 s: NAVSIM's 4 s is the length of its plans)
against the logged (non-reactive) agents and scored
with ``scoring.score_pdm``, its EP normalised by the reference planner's best progress
from the same state.

Everything is deterministic given the episode's seed: the clock only measures.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from resworld_data.world import TICK_RATE_HZ, TICKS_PER_KEYFRAME, RenderConfig

from . import scoring
from .scoring import AgentTracks, EgoTrajectory, MapView, Signals
from .reference import reference_progress_from
from .types import PLAN_HORIZON_S, PLAN_INTERVAL_S, EgoState, Planner, PlannerInput, PrivilegedView, check_plan
from .vehicle import (
    CONTROL_DT_S,
    Reference,
    TrackerParams,
    VehicleParams,
    box_centre,
    control,
    ego_trajectory,
    simulate_plan,
    step,
)
from .world import EpisodeWorld, Traffic, agent_tracks

END_REASONS: tuple[str, ...] = ("completed", "timeout", "off_route", "blocked")
STEPS_PER_PLAN = int(round(PLAN_INTERVAL_S / CONTROL_DT_S))  # 5 control steps per replanning step
HISTORY_S = 1.0  # NAVSIM's start states have this much logged history before them
TTC_TAIL_STEPS = 9  # logged agent steps past a PDM plan's horizon, for the 0.9 s TTC projection


@dataclass(frozen=True)
class EpisodeConfig:
    """How an episode is run.

    Args:
        mode: ``"non-reactive"`` (logged agents) or ``"reactive"`` (IDM agents see the ego).
        render: image size and cameras (the model's manifest's); what the planner sees.
        budget_s: planner time per call (nuPlan: 1 s); calls over it are counted as misses.
        off_route_m: the ``off_route`` end (module docstring).
        blocked_s: the ``blocked`` end.
        completion_tolerance_m: the ``completed`` end: this close to the route's end.
        vehicle, tracker: the ego's bicycle and its LQR tracker.
    """

    mode: str = "non-reactive"
    render: RenderConfig = field(default_factory=RenderConfig)
    budget_s: float = 1.0
    off_route_m: float = 15.0
    blocked_s: float = 45.0
    completion_tolerance_m: float = 0.5
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)

    def __post_init__(self) -> None:
        from .world import MODES

        if self.mode not in MODES:
            raise ValueError(f"EpisodeConfig.mode must be one of {list(MODES)}, got {self.mode!r}")
        for name in ("budget_s", "off_route_m", "blocked_s", "completion_tolerance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EpisodeConfig.{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class EpisodeResult:
    """What one closed-loop episode produced, ready for ``scoring.score_closed_loop``.

    ``ego`` is the driven trajectory at 10 Hz (box centres); ``agents`` the agents at the
    same times (valid within ``world.AGENT_RANGE_M`` of the ego); ``signals.red`` has a
    row per ego time. Per replanning step (R of them): ``latencies_s`` (R,) the planner
    call times by the episode's clock, ``commands`` (R,) the commands given, ``plans``
    (R, 6, 2) the plans as returned (planning frame at plan time), ``plan_times_s`` (R,).
    """

    episode_id: str
    planner: str
    mode: str
    ego: EgoTrajectory
    agents: AgentTracks
    map: MapView
    signals: Signals
    route_length_m: float
    progress_m: float  # furthest projection of the box centre onto the route
    end_reason: str
    latencies_s: np.ndarray
    budget_s: float
    commands: np.ndarray
    plans: np.ndarray
    plan_times_s: np.ndarray

    @property
    def completed(self) -> bool:
        return self.end_reason == "completed"

    @property
    def budget_misses(self) -> int:
        return int(np.sum(self.latencies_s > self.budget_s))

    @property
    def route_completion(self) -> float:
        return float(min(self.progress_m / self.route_length_m, 1.0))


@dataclass(frozen=True, eq=False)
class PlanStep:
    """One replanning step of ``run_episode`` as it happened, for an :class:`EpisodeObserver`.

    ``states`` and ``boxes``/``speeds`` run from the episode start to now (one entry per
    10 Hz control step, the last one the current step's: ``states[-1] is state``);
    ``plan`` is the returned plan (planning frame of ``state``), ``latency_s`` its call time.
    """

    world: EpisodeWorld
    traffic: Traffic
    planner: str
    inp: PlannerInput
    state: EgoState
    t: float
    route_s: float
    progress_m: float
    plan: np.ndarray
    latency_s: float
    budget_s: float
    states: tuple[EgoState, ...]
    boxes: tuple[np.ndarray, ...]
    speeds: tuple[np.ndarray, ...]
    vehicle: VehicleParams
    tracker: TrackerParams


class EpisodeObserver(Protocol):
    """Sees every replanning step of an episode and its end (the live viewer, recordings).

    Called on the driving thread, right after each plan; it must not keep the driving
    waiting (``resworld_drive.watch`` queues without blocking). What it raises ends the episode.
    """

    def on_plan(self, step: PlanStep) -> None: ...

    def on_end(self, result: "EpisodeResult") -> None: ...


def privileged_view(world: EpisodeWorld, traffic: Traffic, state: EgoState, t: float, route_s: float) -> PrivilegedView:
    """The reference planner's view of ``traffic`` at time ``t`` with the ego at ``state``."""
    boxes, speed = traffic.agents(t)
    return PrivilegedView(route=world.route.extended, route_length_m=world.route.length, route_s=route_s,
                          agent_boxes=boxes, agent_speed=speed, agent_kind=traffic.kind, stop_lines=world.stop_line_ends,
                          red=world.red(np.atleast_1d(traffic.signal_time(t)))[0], road_map=world.scene.road_map,
                          map_view=world.map_view(), ego=state)


def planner_input(world: EpisodeWorld, traffic: Traffic, state: EgoState, t: float, step_index: int,
                  route_s: float, render: RenderConfig, privileged: bool, episode_id: str) -> PlannerInput:
    """The planner's view at time ``t`` of ``traffic`` from the simulated ``state`` (cameras rendered there).

    ``timestamp`` is seconds since the episode's start tick, so that the start states
    of ``pdm_start_states`` (each with the traffic from its own tick) keep their order.
    """
    renderer = world.scene.renderer(render)
    pose = state.ego_to_global()
    images, _ = renderer.render(pose, traffic.render_boxes(t))
    rig = renderer.rig
    return PlannerInput(
        episode_id=episode_id,
        step=step_index,
        timestamp=float(t + (traffic.start_tick - world.spec.start_tick) / TICK_RATE_HZ),
        camera_names=rig.names,
        images=images,
        intrinsics=rig.intrinsics.copy(),
        cam_to_ego=rig.cam_to_ego.copy(),
        post_rot=rig.post_rot.copy(),
        post_tran=rig.post_tran.copy(),
        ego_to_global=pose,
        ego_status=state.ego_status(),
        command=world.command(state, route_s),
        privileged=privileged_view(world, traffic, state, t, route_s) if privileged else None,
    )


def run_episode(world: EpisodeWorld, planner: Planner, config: EpisodeConfig = EpisodeConfig(),
                clock: Callable[[], float] = time.perf_counter, observer: EpisodeObserver | None = None) -> EpisodeResult:
    """Drive one episode closed-loop (module docstring); ``planner.finish`` runs whatever happens.

    ``observer`` sees each replanning step after its plan (outside the timed call) and the result.
    """
    vehicle = config.vehicle
    episode_id = world.episode_id
    traffic = world.traffic(config.mode)
    privileged = bool(getattr(planner, "privileged", False))
    route = world.route
    dt = CONTROL_DT_S
    max_steps = int(round(world.spec.timeout_s / dt))

    state = world.start_state()
    traffic.advance(0.0, state, state, dt)
    route_s = route.project(box_centre(state, vehicle), 0.0)
    progress = route_s
    states, times, boxes, speeds = [state], [0.0], [], []
    latencies, commands, plans, plan_times = [], [], [], []
    reference: Reference | None = None
    plan_t0 = 0.0
    still_since: float | None = None
    end_reason = "timeout"
    planner.start(episode_id)
    try:
        for n in range(max_steps):
            t = n * dt
            agent_boxes, agent_speed = traffic.agents(t)
            boxes.append(agent_boxes)
            speeds.append(agent_speed)
            if n % STEPS_PER_PLAN == 0:
                inp = planner_input(world, traffic, state, t, n // STEPS_PER_PLAN, route_s, config.render,
                                    privileged, episode_id)
                start = clock()
                plan = check_plan(planner.plan(inp))
                latencies.append(clock() - start)
                commands.append(inp.command)
                plans.append(plan)
                plan_times.append(t)
                reference, plan_t0 = Reference.from_plan(state, plan), t
                if observer is not None:
                    observer.on_plan(PlanStep(world, traffic, planner.name, inp, state, t, route_s, float(progress), plan,
                                              latencies[-1], config.budget_s, tuple(states), tuple(boxes), tuple(speeds),
                                              vehicle, config.tracker))
            assert reference is not None, "the first control step is a replanning step"
            accel, rate = control(state, reference, t - plan_t0, vehicle, config.tracker, dt)
            new = step(state, accel, rate, dt, vehicle)
            traffic.advance(t + dt, state, new, dt)
            state = new
            states.append(state)
            times.append(t + dt)
            centre = box_centre(state, vehicle)
            route_s = route.project(centre, route_s)
            progress = max(progress, route_s)
            still_since = None if state.speed >= 0.1 else (t + dt if still_since is None else still_since)
            if route_s >= route.length - config.completion_tolerance_m:
                end_reason = "completed"
                break
            nearest, _ = route.point_at(route_s)
            if np.linalg.norm(centre - nearest) > config.off_route_m:
                end_reason = "off_route"
                break
            if still_since is not None and t + dt - still_since >= config.blocked_s:
                end_reason = "blocked"
                break
    finally:
        planner.finish()
    final_boxes, final_speed = traffic.agents(times[-1])
    boxes.append(final_boxes)
    speeds.append(final_speed)

    time_s = np.array(times)
    ego = ego_trajectory(states, vehicle, time_s)
    result = EpisodeResult(
        episode_id=episode_id,
        planner=planner.name,
        mode=config.mode,
        ego=ego,
        agents=agent_tracks(np.stack(boxes), np.stack(speeds), traffic.kind, ego.xy),
        map=world.map_view(),
        signals=world.signals(traffic.signal_time(time_s)),
        route_length_m=route.length,
        progress_m=float(progress),
        end_reason=end_reason,
        latencies_s=np.array(latencies),
        budget_s=config.budget_s,
        commands=np.array(commands, dtype=np.int64),
        plans=np.array(plans).reshape(-1, 6, 2),
        plan_times_s=np.array(plan_times),
    )
    if observer is not None:
        observer.on_end(result)
    return result


# --------------------------------------------------------------------------- NAVSIM-style PDM starts


@dataclass(frozen=True, eq=False)
class PdmStart:
    """One NAVSIM-style start state: the logged ego at a keyframe ``tick`` of the scene."""

    tick: int
    state: EgoState
    route_s: float  # the logged ego's box centre projected onto the episode route


def pdm_start_states(world: EpisodeWorld) -> list[PdmStart]:
    """Start states along the logged ego drive: every keyframe tick from 1 s after the
    episode's start tick while the logged ego's box centre, one plan horizon later,
    is still on the route (so progress along it is defined for the whole plan)."""
    scene = world.scene
    first = world.spec.start_tick + int(round(HISTORY_S * TICK_RATE_HZ))
    first += (-first) % TICKS_PER_KEYFRAME
    horizon_ticks = int(round(PLAN_HORIZON_S * TICK_RATE_HZ))
    # the logged agents are read a TTC tail past the horizon
    reach_ticks = int(np.ceil((PLAN_HORIZON_S + TTC_TAIL_STEPS * CONTROL_DT_S) * TICK_RATE_HZ)) + 1
    starts = []
    for tick in range(first, scene.num_ticks - reach_ticks, TICKS_PER_KEYFRAME):
        if scene.log.s[tick + horizon_ticks, 0] > world.route.s_end:
            break
        state = world.start_state(tick)
        starts.append(PdmStart(tick, state, float(scene.log.s[tick, 0] - world.route.s_start)))
    return starts


@dataclass(frozen=True, eq=False)
class PdmCase:
    """One start's plan, its simulation and its PDM score."""

    start: PdmStart
    plan: np.ndarray  # (6, 2), planning frame of the start state
    ego: EgoTrajectory  # 0 ... horizon at 10 Hz
    result: scoring.PdmResult
    reference_progress_m: float  # the reference planner's best weighted progress from the same state
    latency_s: float


def pdm_world(world: EpisodeWorld, start: PdmStart, states: list[EgoState],
              vehicle: VehicleParams = VehicleParams()) -> tuple[EgoTrajectory, AgentTracks, Signals]:
    """The simulated states of one plan from ``start`` with the logged agents and signals at their times.

    The agents run ``TTC_TAIL_STEPS`` past the last state, from the log, for the TTC
    projection (NAVSIM's log reaches past the horizon too).
    """
    traffic = world.traffic_from(start.tick)
    times = np.arange(len(states)) * CONTROL_DT_S
    ego = ego_trajectory(states, vehicle, times)
    agent_times = np.arange(len(states) + TTC_TAIL_STEPS) * CONTROL_DT_S
    per_step = [traffic.agents(float(t)) for t in agent_times]
    ego_xy = np.concatenate([ego.xy, np.repeat(ego.xy[-1:], TTC_TAIL_STEPS, axis=0)])
    agents = agent_tracks(np.stack([b for b, _ in per_step]), np.stack([s for _, s in per_step]), traffic.kind,
                          ego_xy)
    return ego, agents, world.signals(traffic.signal_time(times))


def run_pdm(world: EpisodeWorld, planner: Planner, config: EpisodeConfig = EpisodeConfig(),
            clock: Callable[[], float] = time.perf_counter, every: int = 1) -> list[PdmCase]:
    """NAVSIM's protocol on every ``every``-th start of ``pdm_start_states``.

    Each start's single plan (cameras rendered at the logged pose) is simulated
    non-reactively for its horizon and scored with ``scoring.score_pdm``, EP normalised
    by the reference planner's proposals from the same state against the same logged
    agents. The planner sees the starts in time order within one session
    (``<episode id>.pdm``), as a log replay would show them.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    privileged = bool(getattr(planner, "privileged", False))
    session = world.episode_id + ".pdm"
    horizon = int(round(PLAN_HORIZON_S / CONTROL_DT_S))
    cases = []
    planner.start(session)
    try:
        for k, start in enumerate(pdm_start_states(world)[::every]):
            traffic = world.traffic_from(start.tick)
            inp = planner_input(world, traffic, start.state, 0.0, k, start.route_s, config.render, True, session)
            _, logged, _ = pdm_world(world, start, [start.state] * (horizon + 1), config.vehicle)
            normaliser = reference_progress_from(inp.privileged, logged, world.map_view(), vehicle=config.vehicle,
                                                 tracker=config.tracker)
            if not privileged:
                inp = replace(inp, privileged=None)
            t0 = clock()
            plan = check_plan(planner.plan(inp))
            latency = clock() - t0
            states = simulate_plan(start.state, plan, PLAN_HORIZON_S, config.vehicle, config.tracker)
            ego, agents, _ = pdm_world(world, start, states, config.vehicle)
            result = scoring.score_pdm(ego, agents, world.map_view(), normaliser, start.route_s)
            cases.append(PdmCase(start, plan, ego, result, normaliser, latency))
    finally:
        planner.finish()
    return cases
