"""Scenario events (``WorldConfig.events``): off by default, on in ``WorldConfig.dynamic()``.

The default world is pinned by digests of its traffic log and of a few frames, taken
from the generator as it was before the events existed.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

import resworld_cli as cli
from resworld_data.world import AGENT_PEDESTRIAN, RenderConfig, Scene, SynthDataset, WorldConfig
from resworld_data.world.config import EventConfig
from resworld_data.world.event_report import CAUSES, event_shares, scene_shares
from resworld_data.world.events import (
    CROSSING_COLOUR,
    EVENT_CROSSWALK,
    EVENT_CUT_IN,
    EVENT_JAYWALK,
    EVENT_NAMES,
    EVENT_PULL_OUT,
)
from resworld_data.world.scene import scene_occurrences
from resworld_data.world.traffic import BOUND_WALKER

PIN_RENDER = RenderConfig(height=32, width=88)
PIN_FIELDS = ("images", "depth", "ego_to_global", "ego_status", "can_bus_row", "gt_future", "gt_future_valid",
              "agent_boxes", "agent_valid", "agent_class", "agent_ids", "agent_boxes_now")
# sha256 of the log (s, v, a) and of frames at these ticks, 6 s scenes of WorldConfig()
PINNED = {
    (0, (0, 30, 72)): "794e6672d659d76e3869f3967fde1a5f1b3458d87d5d2d5010e57caf899c5dd9",
    ((3, 1), (0, 37, 60)): "b25f3d30188abb6e3237b553b968cf3c0872047fbc1ab913a384ea3347edc283",
}
RATE_SCENES = 24  # placement happens when the warm-up ends: short scenes suffice
DYNAMIC = WorldConfig.dynamic()


def _digest(seed: int | tuple[int, int], ticks: tuple[int, ...], config: WorldConfig) -> str:
    scene = Scene.generate(seed, config, duration_s=6.0)
    h = hashlib.sha256()
    for name in ("s", "v", "a"):
        h.update(np.ascontiguousarray(getattr(scene.log, name)).tobytes())
    for t in ticks:
        frame = scene.frame_at_tick(t, render=PIN_RENDER)
        for name in PIN_FIELDS:
            h.update(np.ascontiguousarray(getattr(frame, name)).tobytes())
        h.update(str(frame.command).encode())
    return h.hexdigest()


@pytest.mark.parametrize("seed, ticks", list(PINNED))
def test_default_world_is_the_world_it_was(seed, ticks) -> None:
    assert not WorldConfig().events.enabled
    assert _digest(seed, ticks, WorldConfig()) == PINNED[(seed, ticks)]
    # an explicit all-zero event section is the default world too
    assert _digest(seed, ticks, WorldConfig(events=EventConfig())) == PINNED[(seed, ticks)]
    assert Scene.generate(seed, WorldConfig(), duration_s=0.5).events is None


@pytest.fixture(scope="module")
def placements() -> list[Scene]:
    return [Scene.generate((0, i), DYNAMIC, duration_s=0.5) for i in range(RATE_SCENES)]


def _within_poisson(count: int, expected: float, sigmas: float = 3.5) -> bool:
    return abs(count - expected) <= sigmas * np.sqrt(max(expected, 1.0))


def test_events_are_placed_at_their_configured_rates(placements: list[Scene]) -> None:
    ev = DYNAMIC.events
    kinds = np.concatenate([s.events.plan.crossings.kind for s in placements])
    vehicles = np.concatenate([s.events.plan.vehicle_kind for s in placements])
    exposure = {name: sum(s.events.plan.exposure[name] for s in placements) for name in EVENT_NAMES[:4]}
    # crosswalks: a binomial share of those on the ego's route within the horizon
    n_cross = exposure["crosswalk_crossing"]
    share = np.sum(kinds == EVENT_CROSSWALK) / n_cross
    assert abs(share - ev.crosswalk_p) <= 3.5 * np.sqrt(ev.crosswalk_p * (1 - ev.crosswalk_p) / n_cross)
    # the rest: Poisson counts over km of eligible route / minutes of scene
    assert _within_poisson(int(np.sum(kinds == EVENT_JAYWALK)), ev.jaywalk_per_km * exposure["jaywalking"])
    assert _within_poisson(int(np.sum(vehicles == EVENT_PULL_OUT)), ev.pull_out_per_km * exposure["pull_out"])
    assert _within_poisson(int(np.sum(vehicles == EVENT_CUT_IN)), ev.cut_in_per_min * exposure["cut_in"])
    for name in ("jaywalking", "pull_out", "cut_in"):
        assert exposure[name] > 0, name


def test_a_rate_of_zero_places_nothing() -> None:
    only = WorldConfig(events=EventConfig(jaywalk_per_km=40.0))
    scene = Scene.generate((0, 1), only, duration_s=0.5)
    assert set(scene.events.plan.crossings.kind.tolist()) <= {EVENT_JAYWALK}
    assert len(scene.events.plan.vehicle_kind) == 0 and len(scene.events.log.brake) == 0


@pytest.fixture(scope="module")
def run() -> Scene:
    """A dynamic 20 s scene: a crosswalk crossing right in front of the ego at the start."""
    return Scene.generate((0, 3), DYNAMIC, duration_s=19.5)


def test_same_seed_same_events(run: Scene) -> None:
    again = Scene.generate((0, 3), DYNAMIC, duration_s=19.5)
    for name in ("start", "end", "speed", "route_s", "kind"):
        np.testing.assert_array_equal(getattr(run.events.plan.crossings, name),
                                      getattr(again.events.plan.crossings, name), err_msg=name)
    for name in ("vehicle_start", "crossing_start", "brake", "progress", "ego_bound", "ego_leader"):
        np.testing.assert_array_equal(getattr(run.events.log, name), getattr(again.events.log, name), err_msg=name)
    np.testing.assert_array_equal(run.log.s, again.log.s)
    assert scene_occurrences(run) == scene_occurrences(again)
    other = Scene.generate((0, 4), DYNAMIC, duration_s=19.5)
    assert scene_occurrences(other) != scene_occurrences(run)


def test_a_longer_scene_is_the_same_world(run: Scene) -> None:
    short = Scene.generate((0, 3), DYNAMIC, duration_s=6.0)
    for name in ("start", "end", "speed", "route_s", "kind"):
        np.testing.assert_array_equal(getattr(run.events.plan.crossings, name),
                                      getattr(short.events.plan.crossings, name), err_msg=name)
    for name in ("vehicle_kind", "offset0", "duration_s", "hold_tick", "force_s"):
        np.testing.assert_array_equal(getattr(run.events.plan, name), getattr(short.events.plan, name), err_msg=name)
    n = short.num_ticks
    np.testing.assert_array_equal(short.log.s, run.log.s[:n])
    np.testing.assert_array_equal(short.events.log.progress, run.events.log.progress[:n])


def _magenta(pixels: np.ndarray) -> np.ndarray:
    r, g, b = (pixels[..., i].astype(int) for i in range(3))
    return (r > 110) & (b > 90) & (r - g > 70) & (b - g > 50)


def test_crossing_pedestrians_are_in_the_images_and_the_annotations(run: Scene) -> None:
    render = RenderConfig(height=96, width=256)
    first_ped = len(run.fleet.routes) - 1 + len(run.parked) + len(run.pedestrians.speed)
    walking = [o for o in scene_occurrences(run) if o.kind == EVENT_CROSSWALK]
    assert walking, "the scene's first crossing"
    tick = walking[0].first_tick + 24  # 2 s into the walk
    frame = run.frame_at_tick(tick, render=render)
    agent = walking[0].agent
    assert agent >= first_ped
    (k,) = np.flatnonzero(frame.agent_ids == agent)
    assert frame.agent_class[k] == AGENT_PEDESTRIAN
    # it walks across the road: its velocity is its walking speed, sideways to the ego
    speed = run.events.plan.crossings.speed[agent - first_ped]
    assert np.hypot(*frame.agent_velocity[k]) == pytest.approx(speed, abs=0.05)
    # its box, projected into the cameras, holds pixels of its shirt colour
    renderer = run.renderer(render)
    xy = run.agent_poses(tick)[0][agent]
    size = run.agent_size[agent]
    pose = frame.ego_to_global
    local = np.linalg.solve(pose, np.array([xy[0], xy[1], 0.0, 1.0]))[:3]
    pts = local + np.array([[dx, dy, z] for dx in (-0.3, 0.3) for dy in (-0.3, 0.3) for z in (0.1, size[2] - 0.1)])
    uv, depth = renderer.rig.project(pts)
    found = 0
    for cam in range(len(renderer.rig)):
        if np.all(depth[cam] > 0):
            u0, v0 = np.floor(uv[cam].min(axis=0)).astype(int)
            u1, v1 = np.ceil(uv[cam].max(axis=0)).astype(int) + 1
            box = frame.images[cam, max(v0, 0):max(v1, 0), max(u0, 0):max(u1, 0)]
            found += int(_magenta(box).sum())
    assert found >= 3
    # and nowhere is that colour where no crossing pedestrian stands: a frame of the default world
    plain = Scene.generate((0, 3), WorldConfig(), duration_s=2.0).frame_at_tick(12, render=render)
    assert _magenta(plain.images).sum() == 0
    assert tuple(CROSSING_COLOUR) == (232, 36, 196)


def _overlap(ped: np.ndarray, ped_size: np.ndarray, veh: np.ndarray, veh_heading: np.ndarray,
             veh_size: np.ndarray) -> np.ndarray:
    """(Q, N) whether a pedestrian's circumscribed circle meets a vehicle's rectangle (conservative)."""
    r = 0.5 * np.hypot(ped_size[:, 0], ped_size[:, 1])[:, None]
    d = ped[:, None, :] - veh[None, :, :]
    c, s = np.cos(veh_heading), np.sin(veh_heading)
    lon, lat = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    return (np.abs(lon) < veh_size[:, 0] / 2 + r) & (np.abs(lat) < veh_size[:, 1] / 2 + r)


def test_vehicles_and_the_ego_yield_to_crossing_pedestrians(run: Scene) -> None:
    crossings = run.events.plan.crossings
    assert np.sum(run.events.log.crossing_start >= 0) >= 2
    assert np.any(run.events.log.ego_bound == BOUND_WALKER), "the ego waited for a pedestrian"
    for tick in range(run.num_ticks):
        xy, heading = run._fleet_pose(tick)
        peds = crossings.xy(run.events.log.progress[tick])
        hit = _overlap(peds, crossings.size, xy, heading, run.fleet.size)
        assert not hit.any(), f"tick {tick}: pedestrian/vehicle pairs {np.argwhere(hit).tolist()}"


def test_event_vehicles_are_moving_vehicles_on_the_ego_route(run: Scene) -> None:
    plan = run.events.plan
    assert plan.first_vehicle == 1 + DYNAMIC.num_vehicles
    assert len(run.fleet.routes) == plan.first_vehicle + len(plan.vehicle_kind)
    for j in range(len(plan.vehicle_kind)):
        assert run.fleet.routes[plan.first_vehicle + j] is run.fleet.routes[0]
    started = [o for o in scene_occurrences(run) if o.kind in (EVENT_CUT_IN, EVENT_PULL_OUT)]
    assert started
    for o in started:  # once the lane change is over the vehicle is on the ego's lane centre
        fleet_index = o.agent + 1
        j = fleet_index - plan.first_vehicle
        end = int(o.first_tick + plan.duration_s[j] * 12) + 1
        if end < run.num_ticks:
            assert run.events.offset(len(run.fleet.routes), end)[fleet_index] == pytest.approx(0.0, abs=1e-9)
        assert abs(run.events.offset(len(run.fleet.routes), o.first_tick)[fleet_index]) > 2.0


def test_event_shares_are_counted(run: Scene) -> None:
    counts = scene_shares(run)
    shares = counts.shares()
    assert shares["frames"] == run.num_frames("keyframe")
    assert shares["events"]["crosswalk_crossing"] >= 1 and shares["active_share"]["crosswalk_crossing"] > 0
    assert all(0.0 <= v <= 1.0 for v in shares["active_share"].values())
    assert counts.deviating == sum(counts.causes.values())
    assert counts.causes["crossing_pedestrian"] > 0
    assert set(shares["cause_share_of_deviating"]) == set(CAUSES)
    # the default world, counted the same way, has no events
    plain = event_shares(0, 1, WorldConfig(), duration_s=4.0)
    assert sum(plain.occurred.values()) == 0 and plain.causes["crossing_pedestrian"] == 0


def test_resworld_synth_writes_the_dynamic_world(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "ds"
    argv = ["synth", "--scenes", "1", "--seed", "0", "--out", str(out), "--frames-per-scene", "4", "--height", "16",
            "--width", "32", "--no-depth", "--world", "dynamic"]
    assert cli.main(argv) == 0
    assert "events active in frames:" in capsys.readouterr().out
    index = json.loads((out / "index.json").read_text())
    assert index["world_config"]["events"]["crosswalk_p"] == DYNAMIC.events.crosswalk_p
    world = WorldConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in index["world_config"].items()})
    assert world == DYNAMIC
    meta = json.loads((out / "scene-0000" / "scene.json").read_text())
    scene = Scene.generate((0, 0), world, duration_s=index["duration_s"])
    assert meta["events"] == [{"kind": o.name, "agent_id": o.agent, "first_tick": o.first_tick,
                               "last_tick": o.last_tick} for o in scene_occurrences(scene)]
    frame = SynthDataset(out).frame("scene-0000", 3)
    np.testing.assert_allclose(frame.agent_velocity, scene.frame(3, render=RenderConfig(16, 32)).agent_velocity)
    # the default world's index has no event section (as before events existed)
    plain = tmp_path / "plain"
    assert cli.main(argv[:-2] + ["--quiet"] + ["--out", str(plain)]) == 0
    assert "events" not in json.loads((plain / "index.json").read_text())["world_config"]
