"""Scenario events in the closed loop: the default world's traffic is as it was, and a
planner that ignores a crossing pedestrian or a hard-braking leader hits it where the
reference planner waits."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from resworld_data.world import TICK_RATE_HZ, RenderConfig, WorldConfig
from resworld_data.world.config import EventConfig
from resworld_data.world.scene import scene_occurrences
from resworld_drive import scoring
from resworld_drive.episode import EpisodeConfig, run_episode
from resworld_drive.planners import ConstantVelocityPlanner
from resworld_drive.reference import ReferencePlanner
from resworld_drive.scoring import KIND_PEDESTRIAN, KIND_VEHICLE
from resworld_drive.world import EpisodeSpec, EpisodeWorld

SMALL = WorldConfig(grid_size=(3, 3), num_vehicles=12, num_parked=10, num_pedestrians=10)
# pedestrians only: a crosswalk crossing starts just ahead of the ego of seed 4
CROSSING = WorldConfig(grid_size=(3, 3), num_vehicles=12, num_parked=10, num_pedestrians=10,
                       events=EventConfig(jaywalk_per_km=40.0, crosswalk_p=0.5))
# hard brakes only: the ego of seed 12 follows a leader that brakes hard within 1 s
BRAKING = WorldConfig(grid_size=(3, 3), num_vehicles=12, num_parked=10, num_pedestrians=10,
                      events=EventConfig(hard_brake_per_min=60.0))
TINY = RenderConfig(height=16, width=32)
# sha256 of Traffic.agents, render_boxes and kind in both modes, seed 3 of SMALL, from
# the simulator as it was before the events existed
PINNED_TRAFFIC = "1a7073a45a4bb994e3c285156803096ba876e342e24c549c5fdc15621812bcd5"


def test_default_world_traffic_is_the_traffic_it_was() -> None:
    world = EpisodeWorld.build(EpisodeSpec(seed=3, route_length_m=150.0, timeout_s=20.0, world=SMALL))
    assert world.scene.events is None
    h = hashlib.sha256()
    for mode in ("non-reactive", "reactive"):
        traffic = world.traffic(mode)
        ego = world.start_state()
        for k in range(1, 13):
            t = k * 0.25
            traffic.advance(t, ego, ego, 0.25)
            boxes, speed = traffic.agents(t)
            h.update(boxes.tobytes())
            h.update(speed.tobytes())
            rendered = traffic.render_boxes(t)
            for name in ("centre", "heading", "size", "colour", "style"):
                h.update(np.ascontiguousarray(getattr(rendered, name)).tobytes())
        h.update(traffic.kind.tobytes())
    assert h.hexdigest() == PINNED_TRAFFIC


@pytest.fixture(scope="module")
def world() -> EpisodeWorld:
    return EpisodeWorld.build(EpisodeSpec(seed=4, route_length_m=150.0, timeout_s=12.0, world=CROSSING))


def _crossing_agents(world: EpisodeWorld) -> np.ndarray:
    """Indices of the crossing pedestrians among ``Traffic.agents`` (after the sidewalk ones)."""
    scene = world.scene
    first = len(scene.fleet.routes) - 1 + len(scene.parked) + len(scene.pedestrians.speed)
    return first + np.arange(len(scene.events.plan.crossings))


def test_crossing_pedestrians_are_agents_of_both_modes(world: EpisodeWorld) -> None:
    scene = world.scene
    crossing = _crossing_agents(world)
    assert len(crossing) and scene.events.log.crossing_start.max() >= 0
    for mode in ("non-reactive", "reactive"):
        traffic = world.traffic(mode)
        assert np.all(traffic.kind[crossing] == KIND_PEDESTRIAN)
        state = world.start_state()
        for k in range(1, 25):
            traffic.advance(k / TICK_RATE_HZ, state, state, 1.0 / TICK_RATE_HZ)
        for tick in (0, 12, 24):
            boxes, speed = traffic.agents(tick / TICK_RATE_HZ)
            logged = scene.agent_poses(tick)[0][crossing]
            np.testing.assert_allclose(boxes[crossing, :2], logged, atol=1e-9)
            assert np.all(speed[crossing] >= 0)
        assert len(traffic.render_boxes(1.0)) == len(scene.boxes_at(12))


def _collisions(result) -> list[scoring.Collision]:
    _, events = scoring.no_at_fault_collision(result.ego, result.agents, result.map)
    return [e for e in events if e.at_fault]


def test_constant_velocity_hits_the_crossing_pedestrian_the_reference_waits_for(world: EpisodeWorld) -> None:
    crossing = set(_crossing_agents(world).tolist())
    blind = run_episode(world, ConstantVelocityPlanner(), EpisodeConfig(render=TINY))
    hits = _collisions(blind)
    assert any(e.agent in crossing and e.kind == KIND_PEDESTRIAN for e in hits), hits
    careful = run_episode(world, ReferencePlanner(), EpisodeConfig(render=TINY))
    assert _collisions(careful) == []
    assert careful.progress_m > 10.0  # it waited and went on, not stood still


def test_constant_velocity_hits_the_hard_braking_leader_the_reference_keeps_clear_of() -> None:
    world = EpisodeWorld.build(EpisodeSpec(seed=12, route_length_m=150.0, timeout_s=12.0, world=BRAKING))
    brakes = [o for o in scene_occurrences(world.scene) if o.name == "hard_brake"]
    assert brakes and brakes[0].first_tick < TICK_RATE_HZ
    blind = run_episode(world, ConstantVelocityPlanner(), EpisodeConfig(render=TINY))
    # the agent it hits is the leader, during its brake or the 3 s after
    assert any(e.kind == KIND_VEHICLE and any(e.agent == o.agent and o.first_tick / TICK_RATE_HZ <= e.time_s
                                              <= o.last_tick / TICK_RATE_HZ + 3.0 for o in brakes)
               for e in _collisions(blind)), _collisions(blind)
    careful = run_episode(world, ReferencePlanner(), EpisodeConfig(render=TINY))
    assert _collisions(careful) == []
    assert careful.progress_m > 10.0
