"""The world as the closed loop sees it: map, route, command, signals, both traffic modes."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from resworld_data.world import TICK_RATE_HZ, WorldConfig
from resworld_data.world.roads import TURN_LEFT
from resworld_drive.scoring import KIND_PEDESTRIAN, KIND_STATIC, KIND_VEHICLE, box_polygons
from resworld_drive.types import EgoState
from resworld_drive.vehicle import VehicleParams
from resworld_drive.world import (
    ROUTE_LENGTH_RANGE_M,
    EpisodeSpec,
    EpisodeWorld,
    episode_counts,
)

SMALL = WorldConfig(grid_size=(3, 3), num_vehicles=12, num_parked=10, num_pedestrians=10)
SEED = 3  # its route goes straight on at one junction, then turns left at the next


@pytest.fixture(scope="module")
def world() -> EpisodeWorld:
    return EpisodeWorld.build(EpisodeSpec(seed=SEED, route_length_m=150.0, timeout_s=20.0, world=SMALL))


def _state_on_route(world: EpisodeWorld, s: float, speed: float) -> EgoState:
    """The ego with its box centred on the route at arc length ``s``."""
    xy, heading = world.route.point_at(s)
    back = VehicleParams().centre_ahead_m
    return EgoState(float(xy[0] - back * np.cos(heading)), float(xy[1] - back * np.sin(heading)), float(heading), speed)


def test_drivable_area_contains_the_logged_ego_drive(world: EpisodeWorld) -> None:
    scene = world.scene
    length, width = VehicleParams().length_m, VehicleParams().width_m
    xy, heading = scene.fleet.pose(scene.log.s[::3].T)  # (N, T, 2), (N, T)
    n = xy.shape[1]
    footprints = box_polygons(np.column_stack([xy[0], np.full(n, length), np.full(n, width), heading[0]]))
    drivable = world.map_view().drivable
    assert all(drivable.contains(p) for p in footprints)


def test_drivable_area_agrees_with_the_raster(world: EpisodeWorld) -> None:
    road_map = world.scene.road_map
    pts = np.random.default_rng(0).uniform(road_map.nodes.min(0) - 20, road_map.nodes.max(0) + 20, (20000, 2))
    inside = shapely.intersects_xy(world.map_view().drivable, pts[:, 0], pts[:, 1])
    agree = inside == road_map.is_drivable(pts)
    assert agree.mean() > 0.995
    # where they disagree the point is within a raster cell of the boundary
    boundary = world.map_view().drivable.boundary
    assert max(boundary.distance(shapely.Point(p)) for p in pts[~agree]) < 0.15


def test_route_is_a_stretch_of_the_logged_route(world: EpisodeWorld) -> None:
    lo, hi = ROUTE_LENGTH_RANGE_M
    assert lo <= world.route.length <= hi
    start_centre, _ = world.scene.fleet.pose(world.scene.log.s[0])
    np.testing.assert_allclose(world.route.xy[0], start_centre[0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(np.diff(world.route.xy, axis=0), axis=1), 0.5, atol=0.02)
    assert world.map_view().route.length == pytest.approx(world.route.length, rel=0.01)
    with pytest.raises(ValueError, match="route_length_m"):
        EpisodeSpec(seed=0, route_length_m=100.0)


def test_command_comes_from_the_route_ahead(world: EpisodeWorld) -> None:
    left = int(np.nonzero(world.route.turns == TURN_LEFT)[0][0])
    stop = float(world.route.stop_s[left])
    # 8 m/s: the rule reads the route 24 m ahead, well into the left turn
    assert world.command(_state_on_route(world, stop - 8.0, 8.0), stop - 8.0) == 1
    # standing still it reads where the ego is: straight
    assert world.command(_state_on_route(world, stop - 8.0, 0.0), stop - 8.0) == 2
    # on the straight stretch at the start
    assert world.command(_state_on_route(world, 1.0, 3.0), 1.0) == 2
    assert world.has_turn()


def test_signals_follow_the_signal_plan(world: EpisodeWorld) -> None:
    traffic = world.traffic("non-reactive")
    times = np.arange(0.0, 20.0, 0.5)
    red = world.red(traffic.signal_time(times))
    lights = world.scene.lights
    clock = (world.scene.config.warmup_s * TICK_RATE_HZ) / TICK_RATE_HZ + times
    for line in (0, 5, 11):
        green = lights.is_green(world.stop_line_node[line], world.stop_line_axis[line], clock)
        np.testing.assert_array_equal(red[:, line], ~green)
    assert red.any() and (~red).any()  # the plan runs: lines are red and green within 20 s
    signals = world.signals(traffic.signal_time(times))
    assert signals.red.shape == (len(times), len(signals.stop_lines))


def test_non_reactive_traffic_replays_the_log(world: EpisodeWorld) -> None:
    traffic = world.traffic("non-reactive")
    scene = world.scene
    n_moving = len(scene.fleet.routes) - 1
    for tick in (0, 7, 60):
        boxes, speed = traffic.agents(tick / TICK_RATE_HZ)
        xy, heading = scene.agent_poses(tick)
        np.testing.assert_allclose(boxes[:n_moving + len(scene.parked), :2], xy[:n_moving + len(scene.parked)],
                                   atol=1e-9)
        np.testing.assert_allclose(speed[:n_moving], scene.log.v[tick, 1:], atol=1e-12)
    kinds = traffic.kind
    assert set(np.unique(kinds)) == {KIND_VEHICLE, KIND_PEDESTRIAN, KIND_STATIC}
    assert np.sum(kinds == KIND_STATIC) == len(scene.buildings)
    # between ticks the boxes move on continuously
    a, _ = traffic.agents(1.0)
    b, _ = traffic.agents(1.05)
    assert np.abs(b[:n_moving, :2] - a[:n_moving, :2]).max() < 1.0


def test_reactive_traffic_with_the_logged_ego_replays_the_log(world: EpisodeWorld) -> None:
    """The reactive world fed the logged ego's own drive is the logged world again."""
    traffic = world.traffic("reactive")
    dt = 0.1
    previous = world.start_state(0)
    for k in range(1, 31):
        t = k * dt
        tick = int(np.floor(t * TICK_RATE_HZ + 1e-9))
        now = world.start_state(tick)  # the logged ego at the last tick before t: what the world had seen
        traffic.advance(t, previous, now, dt)
        previous = now
    n_moving = len(world.scene.fleet.routes) - 1
    for tick in (6, 24, 36):
        boxes, _ = traffic.agents(tick / TICK_RATE_HZ)
        xy, _ = world.scene.agent_poses(tick)
        np.testing.assert_allclose(boxes[:n_moving, :2], xy[:n_moving], atol=0.05)


def test_reactive_followers_brake_for_a_standing_ego() -> None:
    """An ego that never moves: in the log a vehicle drives through where it stands (seed 0);
    reactive traffic stops behind it."""
    world = EpisodeWorld.build(EpisodeSpec(seed=0, route_length_m=150.0, timeout_s=20.0, world=SMALL))
    stand = world.start_state(0)
    stand = EgoState(stand.x, stand.y, stand.heading, 0.0)
    ego_box = box_polygons(np.array([[*_centre(stand), VehicleParams().length_m, VehicleParams().width_m,
                                      stand.heading]]))[0]
    overlaps = {}
    for mode in ("non-reactive", "reactive"):
        traffic = world.traffic(mode)
        hit = False
        for k in range(1, 151):  # 15 s
            traffic.advance(k * 0.1, stand, stand, 0.1)
            boxes, _ = traffic.agents(k * 0.1)
            hit |= bool(np.any(shapely.intersects(ego_box, box_polygons(boxes[traffic.kind == KIND_VEHICLE]))))
        overlaps[mode] = hit
    assert overlaps == {"non-reactive": True, "reactive": False}


def _centre(state: EgoState) -> np.ndarray:
    back = VehicleParams().centre_ahead_m
    return np.array([state.x + back * np.cos(state.heading), state.y + back * np.sin(state.heading)])


def test_episode_kinds_are_counted(world: EpisodeWorld) -> None:
    counts = episode_counts([world])
    assert counts["episodes"] == 1 and counts["with_turn"] == 1
    assert counts["trivial"] == int(world.is_trivial()) == 0
