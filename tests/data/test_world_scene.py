"""Synthetic world: determinism, ground-truth consistency, commands, frame contents."""

from __future__ import annotations

import numpy as np
import pytest

from resworld_data.world import (
    AGENT_PEDESTRIAN,
    AGENT_VEHICLE,
    EGO_CENTRE_AHEAD_M,
    SURFACE_NAMES,
    RoadMap,
    Scene,
    WorldConfig,
)
from resworld.geometry import (
    can_bus_row,
    check_rigid,
    command_from_future,
    ego_xy_to_planning,
    planning_xy_to_ego,
    rigid_inverse,
)

from .world_helpers import SMALL_WORLD, TINY_RENDER

DURATION_S = 6.0  # 13 keyframes, 73 ticks


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene.generate(7, SMALL_WORLD, duration_s=DURATION_S)


@pytest.fixture(scope="module")
def keyframes(scene: Scene) -> list:
    return list(scene.frames("keyframe", TINY_RENDER))


def _planning_to_global(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return planning_xy_to_ego(xy) @ pose[:2, :2].T + pose[:2, 3]


def test_same_seed_same_frames_different_seed_different(keyframes: list) -> None:
    again = Scene.generate(7, SMALL_WORLD, duration_s=DURATION_S)
    for i in (0, 5, len(keyframes) - 1):
        a, b = keyframes[i], again.frame(i, "keyframe", TINY_RENDER)
        assert a.images.tobytes() == b.images.tobytes()
        assert a.depth.tobytes() == b.depth.tobytes()
        for name in ("ego_to_global", "ego_status", "can_bus_row", "gt_future", "agent_boxes", "agent_ids"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert a.command == b.command
    other = Scene.generate(8, SMALL_WORLD, duration_s=DURATION_S).frame(5, "keyframe", TINY_RENDER)
    assert other.images.tobytes() != keyframes[5].images.tobytes()
    assert not np.allclose(other.ego_to_global, keyframes[5].ego_to_global)


def test_seed_sequences_are_distinct_scenes() -> None:
    cfg = WorldConfig(grid_size=(2, 2), num_vehicles=2, num_parked=2, num_pedestrians=2, warmup_s=0.5)
    a = Scene.generate((3, 0), cfg, duration_s=0.5)
    b = Scene.generate((3, 1), cfg, duration_s=0.5)
    assert not np.allclose(a.road_map.nodes, b.road_map.nodes)
    assert a.scene_id == "scene-3-0"


def test_frame_fields_shapes_dtypes(keyframes: list) -> None:
    f = keyframes[3]
    n, h, w = 6, TINY_RENDER.height, TINY_RENDER.width
    assert f.camera_names == ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK",
                              "CAM_BACK_RIGHT")
    expected = {
        "images": ((n, h, w, 3), np.uint8), "depth": ((n, h, w), np.float32),
        "intrinsics": ((n, 3, 3), np.float32), "cam_to_ego": ((n, 4, 4), np.float64),
        "post_rot": ((n, 3, 3), np.float32), "post_tran": ((n, 3), np.float32),
        "ego_to_global": ((4, 4), np.float64), "ego_status": ((9,), np.float64),
        "can_bus_row": ((18,), np.float64), "gt_future": ((6, 2), np.float64), "gt_future_valid": ((6,), np.bool_),
    }
    for name, (shape, dtype) in expected.items():
        arr = getattr(f, name)
        assert arr.shape == shape and arr.dtype == dtype, (name, arr.shape, arr.dtype)
    a = len(f.agent_ids)
    assert a > 0
    assert f.agent_boxes.shape == (6, a, 5) and f.agent_valid.shape == (6, a)
    assert f.agent_class.shape == (a,) and f.agent_boxes_now.shape == (a, 5)
    assert set(np.unique(f.agent_class)) <= {AGENT_VEHICLE, AGENT_PEDESTRIAN}
    np.testing.assert_array_equal(f.post_rot, np.broadcast_to(np.eye(3), (n, 3, 3)))
    np.testing.assert_array_equal(f.post_tran, 0.0)
    assert f.timestamp == pytest.approx(1.5) and f.tick == 18 and f.is_keyframe
    assert check_rigid(f.ego_to_global) is None
    assert all(check_rigid(c) is None for c in f.cam_to_ego)
    np.testing.assert_allclose(f.can_bus_row, can_bus_row(f.ego_to_global, f.ego_status))
    assert f.ego_to_global[2, 3] == 0.0  # ego origin on the ground


def test_gt_future_matches_later_ego_poses(keyframes: list) -> None:
    last = len(keyframes) - 1
    for i, f in enumerate(keyframes):
        n_valid = min(6, last - i)
        np.testing.assert_array_equal(f.gt_future_valid, np.arange(6) < n_valid)
        np.testing.assert_array_equal(f.gt_future[n_valid:], 0.0)
        positions = np.cumsum(f.gt_future, axis=0)
        to_cur = rigid_inverse(f.ego_to_global)
        for k in range(n_valid):
            later = to_cur @ keyframes[i + k + 1].ego_to_global
            np.testing.assert_allclose(positions[k], ego_xy_to_planning(later[:2, 3]), atol=1e-9)


def test_12hz_stream_is_the_same_scene(scene: Scene, keyframes: list) -> None:
    assert scene.num_frames("12hz") == 6 * (len(keyframes) - 1) + 1
    fast = scene.frame(12, "12hz", TINY_RENDER)
    assert fast.tick == 12 and fast.timestamp == pytest.approx(1.0) and fast.is_keyframe
    assert fast.images.tobytes() == keyframes[2].images.tobytes()
    np.testing.assert_array_equal(fast.gt_future, keyframes[2].gt_future)
    off = scene.frame(13, "12hz", TINY_RENDER)
    assert not off.is_keyframe and off.timestamp == pytest.approx(13 / 12)
    # its future steps are 0.5 s apart too: step 1 ends at tick 19
    rel = rigid_inverse(off.ego_to_global) @ scene.ego_to_global(19)
    np.testing.assert_allclose(off.gt_future[0], ego_xy_to_planning(rel[:2, 3]), atol=1e-9)


def test_command_follows_the_rule(keyframes: list) -> None:
    for f in keyframes:
        final_x = float(np.sum(f.gt_future[:, 0]))
        expected = 0 if final_x >= 2.0 else 1 if final_x <= -2.0 else 2
        assert f.command == expected == command_from_future(f.gt_future)


def test_agent_boxes_agree_across_frames(keyframes: list) -> None:
    """An agent's box at future step k of frame i is its current box at frame i + k."""
    for i in (0, 4):
        f = keyframes[i]
        for k in (1, 3):
            g = keyframes[i + k]
            common, fi, gi = np.intersect1d(f.agent_ids, g.agent_ids, return_indices=True)
            assert len(common) > 0
            assert np.all(f.agent_valid[k - 1, fi])
            pred = _planning_to_global(f.ego_to_global, f.agent_boxes[k - 1, fi, :2])
            seen = _planning_to_global(g.ego_to_global, g.agent_boxes_now[gi, :2])
            np.testing.assert_allclose(pred, seen, atol=1e-6)
            np.testing.assert_allclose(f.agent_boxes[k - 1, fi, 2:4], g.agent_boxes_now[gi, 2:4])
            dh = f.agent_boxes[k - 1, fi, 4] - g.agent_boxes_now[gi, 4]
            dyaw = np.arctan2(f.ego_to_global[1, 0], f.ego_to_global[0, 0]) - np.arctan2(
                g.ego_to_global[1, 0], g.ego_to_global[0, 0])
            np.testing.assert_allclose(np.cos(dh + dyaw), 1.0, atol=1e-6)


def test_ego_drives_on_the_road_and_status_matches_motion(scene: Scene) -> None:
    ticks = np.arange(scene.num_ticks)
    poses = np.stack([scene.ego_to_global(int(t)) for t in ticks])
    heading = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    centre = poses[:, :2, 3] + EGO_CENTRE_AHEAD_M * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    assert np.all(scene.road_map.is_drivable(centre))
    status = np.stack([scene.ego_status(int(t)) for t in ticks])
    speed = status[:, 6]
    assert np.all(speed >= 0) and np.all(status[:, 7:9] == 0)
    # speed ~ travelled distance per tick (central difference), yaw rate ~ heading change
    travelled = np.linalg.norm(np.diff(centre, axis=0), axis=1) * 12
    np.testing.assert_allclose(travelled, 0.5 * (speed[1:] + speed[:-1]), atol=0.15)
    yaw_rate = np.diff(np.unwrap(heading)) * 12
    np.testing.assert_allclose(yaw_rate, 0.5 * (status[1:, 5] + status[:-1, 5]), atol=0.05)


def test_road_map_queries() -> None:
    m = RoadMap(WorldConfig(grid_size=(2, 2)), np.random.default_rng(0))
    nodes = m.nodes
    assert np.all(m.is_drivable(nodes))  # intersection centres
    far = m.origin + 2.0  # raster corner: grass
    assert not m.is_drivable(far[None])[0]
    off_map = np.array([[1e5, 1e5]])
    assert not m.is_drivable(off_map)[0]
    e = m.edges[0]
    u = 0.5 * (e.u0 + e.u1)
    on_lane = e.point(np.array([u, u]), np.array([-m.lane_offset(0), m.lane_offset(1)]))
    assert np.all(m.is_drivable(on_lane))
    sidewalk = e.point(np.array(u), np.array(m.road_half_width + 1.5))
    assert not m.is_drivable(sidewalk[None])[0]


def test_agent_box_headings_are_planning_frame_angles(scene: Scene, keyframes: list) -> None:
    f = keyframes[2]
    _, heading = scene.agent_poses(f.tick)
    world_dir = np.stack([np.cos(heading[f.agent_ids]), np.sin(heading[f.agent_ids])], axis=1)
    planning_dir = ego_xy_to_planning(world_dir @ f.ego_to_global[:2, :2])  # R^T v, then to planning
    box_dir = np.stack([np.cos(f.agent_boxes_now[:, 4]), np.sin(f.agent_boxes_now[:, 4])], axis=1)
    np.testing.assert_allclose(box_dir, planning_dir, atol=1e-9)
    assert np.all(np.abs(f.agent_boxes_now[:, :2]) < 50.0)


def test_vehicles_on_road_pedestrians_on_sidewalks(scene: Scene) -> None:
    vehicles = scene.agent_class == AGENT_VEHICLE
    for tick in (0, 36, scene.num_ticks - 1):
        xy, _ = scene.agent_poses(tick)
        assert np.all(scene.road_map.is_drivable(xy[vehicles]))
        assert np.all(scene.road_map.surface_at(xy[~vehicles]) == SURFACE_NAMES.index("sidewalk"))
