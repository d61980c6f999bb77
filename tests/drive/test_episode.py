"""The closed loop: determinism, what a planner is given, how an episode ends and is timed."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from resworld_data.world import RenderConfig, WorldConfig
from resworld_drive import scoring
from resworld_drive.episode import EpisodeConfig, pdm_start_states, run_episode
from resworld_drive.reference import ReferencePlanner
from resworld_drive.types import PlannerInput
from resworld_drive.world import EpisodeSpec, EpisodeWorld

SMALL = WorldConfig(grid_size=(3, 3), num_vehicles=12, num_parked=10, num_pedestrians=10)
TINY = RenderConfig(height=16, width=32)


class Straight:
    """Straight ahead at ``speed``, whatever the road does; records what it is given."""

    name = "straight"

    def __init__(self, speed: float = 8.0) -> None:
        self.speed = speed
        self.inputs: list[PlannerInput] = []
        self.calls: list[str] = []

    def start(self, episode_id: str) -> None:
        self.calls.append("start")

    def plan(self, inp: PlannerInput) -> np.ndarray:
        self.inputs.append(inp)
        return np.stack([np.zeros(6), self.speed * 0.5 * np.arange(1, 7)], axis=1)

    def finish(self) -> None:
        self.calls.append("finish")


def ticking(step_s: float) -> Iterator[float]:
    t = 0.0
    while True:
        yield t
        t += step_s


def clock_of(step_s: float):
    it = ticking(step_s)
    return lambda: next(it)


@pytest.fixture(scope="module")
def world() -> EpisodeWorld:
    # seed 3: 151 m, straight on at one junction, left at the next; seed 0 starts before a T junction
    return EpisodeWorld.build(EpisodeSpec(seed=3, route_length_m=150.0, timeout_s=40.0, world=SMALL))


def test_same_seed_same_episode() -> None:
    spec = EpisodeSpec(seed=2, route_length_m=150.0, timeout_s=3.0, world=SMALL)
    config = EpisodeConfig(mode="reactive", render=TINY)
    runs = [run_episode(EpisodeWorld.build(spec), ReferencePlanner(), config, clock_of(0.01)) for _ in range(2)]
    a, b = runs
    for name in ("time_s", "xy", "heading", "speed"):
        np.testing.assert_array_equal(getattr(a.ego, name), getattr(b.ego, name))
    np.testing.assert_array_equal(a.agents.boxes, b.agents.boxes)
    np.testing.assert_array_equal(a.plans, b.plans)
    np.testing.assert_array_equal(a.commands, b.commands)
    np.testing.assert_array_equal(a.latencies_s, b.latencies_s)
    assert a.end_reason == b.end_reason == "timeout" and len(a.ego.time_s) == 31


def test_reference_completes_the_route(world: EpisodeWorld) -> None:
    result = run_episode(world, ReferencePlanner(), EpisodeConfig(render=TINY))
    assert result.end_reason == "completed"
    closed = scoring.score_closed_loop(result.ego, result.agents, result.map, result.signals, result.route_length_m)
    assert closed.route_completed and closed.success and closed.driving_score == 1.0, closed.as_row()
    assert result.route_completion == pytest.approx(1.0, abs=0.01)


def test_driving_straight_leaves_the_road() -> None:
    world = EpisodeWorld.build(EpisodeSpec(seed=0, route_length_m=150.0, timeout_s=15.0, world=SMALL))
    planner = Straight()
    result = run_episode(world, planner, EpisodeConfig(render=TINY))
    assert result.end_reason == "off_route"
    assert scoring.drivable_area_compliance(result.ego, result.map) == 0.0
    assert planner.calls == ["start", "finish"]


def test_the_planner_sees_the_simulated_ego(world: EpisodeWorld) -> None:
    planner = Straight(speed=3.0)
    spec = EpisodeSpec(seed=3, route_length_m=150.0, timeout_s=2.0, world=SMALL)
    result = run_episode(EpisodeWorld(world.scene, spec), planner, EpisodeConfig(render=TINY))
    inputs = planner.inputs
    assert [i.timestamp for i in inputs] == [0.0, 0.5, 1.0, 1.5]
    assert [i.step for i in inputs] == [0, 1, 2, 3]
    for inp, k in zip(inputs, (0, 5, 10, 15)):
        assert inp.images.shape == (6, 16, 32, 3) and inp.images.dtype == np.uint8
        assert inp.privileged is None
        # pose and ego status come from the simulated state, not the log
        centre = inp.ego_to_global[:2, 3] + 1.4 * inp.ego_to_global[:2, 0]
        np.testing.assert_allclose(centre, result.ego.xy[k], atol=1e-9)
        assert inp.ego_status[6] == pytest.approx(result.ego.speed[k])
        assert inp.command in (0, 1, 2)
    # the logged ego drives on at about 7 m/s; the simulated one slows to the planned 3 m/s
    assert inputs[-1].ego_status[6] < world.scene.ego_status(18)[6] - 2.0


def test_planner_calls_are_timed_against_the_budget(world: EpisodeWorld) -> None:
    spec = EpisodeSpec(seed=3, route_length_m=150.0, timeout_s=1.0, world=SMALL)
    short = EpisodeWorld(world.scene, spec)
    fast = run_episode(short, Straight(), EpisodeConfig(render=TINY, budget_s=1.0), clock_of(0.25))
    np.testing.assert_allclose(fast.latencies_s, 0.25)
    assert fast.budget_misses == 0
    slow = run_episode(short, Straight(), EpisodeConfig(render=TINY, budget_s=1.0), clock_of(1.5))
    assert slow.budget_misses == len(slow.latencies_s) == 2
    # a slow planner changes nothing but the count
    np.testing.assert_array_equal(fast.ego.xy, slow.ego.xy)


def test_pdm_start_states_follow_the_logged_drive(world: EpisodeWorld) -> None:
    starts = pdm_start_states(world)
    ticks = [s.tick for s in starts]
    assert ticks[0] == 12 and all(b - a == 6 for a, b in zip(ticks, ticks[1:]))
    for start in starts[::10]:
        np.testing.assert_allclose(start.state.ego_to_global(), world.scene.ego_to_global(start.tick), atol=1e-9)
        assert start.state.speed == pytest.approx(world.scene.ego_status(start.tick)[6])
    assert all(s.route_s + 3 * s.state.speed <= world.route.length + 40.0 for s in starts)


def test_episode_config_names_the_bad_field() -> None:
    with pytest.raises(ValueError, match="mode"):
        EpisodeConfig(mode="replay")
    with pytest.raises(ValueError, match="budget_s"):
        EpisodeConfig(budget_s=0.0)
