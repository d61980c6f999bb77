"""Renderer and camera rig: boxes appear where their projection says; depth semantics."""

from __future__ import annotations

import numpy as np
import pytest

from resworld_data.world import Boxes, CameraRig, Renderer, RenderConfig, nominal_intrinsics, scale_intrinsics
from resworld_data.world.population import STYLE_VEHICLE
from resworld.geometry import rigid_inverse

RENDER = RenderConfig(height=64, width=176)


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:2, 3] = [x, y]
    return t


def _ray_box_depth(origin: np.ndarray, direction: np.ndarray, centre: np.ndarray, heading: float,
                   size: np.ndarray) -> float:
    """Independent float64 slab test: ray parameter of the entry point, inf on a miss."""
    c, s = np.cos(heading), np.sin(heading)
    rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    o = rot @ (origin - np.array([centre[0], centre[1], size[2] / 2]))
    d = rot @ direction
    lo, hi = -np.inf, np.inf
    for a in range(3):
        t1, t2 = (-size[a] / 2 - o[a]) / d[a], (size[a] / 2 - o[a]) / d[a]
        lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
    return lo if lo <= hi and lo > 0 else np.inf


def test_intrinsics_follow_the_released_resize_and_crop() -> None:
    rig = CameraRig(256, 704)
    k = nominal_intrinsics(70.0)
    np.testing.assert_allclose(rig.intrinsics64[1], [[k[0, 0] * 0.44, 0, 352], [0, k[0, 0] * 0.44, 450 * 0.44 - 140],
                                                     [0, 0, 1]])
    hfov = 2 * np.degrees(np.arctan(800 / nominal_intrinsics(110.0)[0, 0]))
    assert hfov == pytest.approx(110.0)
    assert rig.intrinsics.dtype == np.float32
    small = scale_intrinsics(k, 96, 256)
    assert small[0, 2] == pytest.approx(128) and small[1, 2] == pytest.approx(450 * 0.16 - (144 - 96))
    # the back camera looks backwards: an ego point behind projects into it, in front of it
    uv, z = rig.project(np.array([[-10.0, 0.0, 1.5]]))
    assert z[4, 0] > 0 and 0 <= uv[4, 0, 0] < 704
    assert z[1, 0] < 0


@pytest.mark.parametrize("box_ego, camera", [((12.0, 1.5), 1), ((-11.0, -1.0), 4), ((3.0, 6.0), 0)])
def test_box_appears_where_its_projection_says(box_ego: tuple[float, float], camera: int) -> None:
    rig = CameraRig(RENDER.height, RENDER.width)
    renderer = Renderer(rig, None, RENDER)
    pose = _pose(120.0, -40.0, 0.7)
    size = np.array([4.2, 1.9, 1.6])
    heading_ego = 0.3
    centre = (pose @ np.array([box_ego[0], box_ego[1], 0.0, 1.0]))[:2]
    boxes = Boxes(centre[None], np.array([heading_ego + 0.7]), size[None],
                  np.array([[210, 20, 20]], dtype=np.uint8), np.array([STYLE_VEHICLE], dtype=np.int8))
    images, depth = renderer.render(pose, boxes)
    # a point on the box axis, low enough that the ray enters below the glass band
    uv, z = rig.project(np.array([[box_ego[0], box_ego[1], 0.5]]))
    u, v = np.round(uv[camera, 0]).astype(int)
    assert 0 <= u < RENDER.width and 0 <= v < RENDER.height and z[camera, 0] > 0
    r, g, b = images[camera, v, u].astype(int)
    assert r > 90 and r > 2.5 * g and r > 2.5 * b, (r, g, b)
    # the depth there is the box's entry point along that pixel's ray
    k = rig.intrinsics64[camera]
    ray_cam = np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0])
    world_from_cam = pose @ rig.cam_to_ego[camera]
    expected = _ray_box_depth(world_from_cam[:3, 3], world_from_cam[:3, :3] @ ray_cam, centre, heading_ego + 0.7, size)
    assert np.isfinite(expected)
    assert depth[camera, v, u] == pytest.approx(expected, rel=1e-4)
    assert z[camera, 0] - 0.5 * np.hypot(size[0], size[1]) <= depth[camera, v, u] <= z[camera, 0]
    # rendering without the box shows no red there
    plain, plain_depth = renderer.render(pose, None)
    assert plain_depth[camera, v, u] != pytest.approx(expected, rel=1e-3)
    assert plain[camera, v, u, 0] < 2.0 * plain[camera, v, u, 1]


def test_ground_depth_and_sky() -> None:
    rig = CameraRig(RENDER.height, RENDER.width)
    _, depth = Renderer(rig, None, RENDER).render(_pose(5.0, 5.0, 2.0), None)
    k = rig.intrinsics64[1]
    height = rig.cam_to_ego[1, 2, 3]
    rows = np.arange(RENDER.height)
    below = rows > k[1, 2] + 0.5
    # level camera: a ground pixel at row v sees depth h * fy / (v - cy); sky is 0
    np.testing.assert_allclose(depth[1, below, 40], height * k[1, 1] / (rows[below] - k[1, 2]), rtol=1e-5)
    np.testing.assert_array_equal(depth[1, rows < k[1, 2] - 0.5, 40], 0.0)


def test_depth_reprojects_to_the_ground_plane() -> None:
    """Unprojecting every ground pixel with its depth lands on z = 0 (global)."""
    rig = CameraRig(RENDER.height, RENDER.width)
    pose = _pose(-3.0, 8.0, -1.1)
    _, depth = Renderer(rig, None, RENDER).render(pose, None)
    v, u = np.mgrid[0:RENDER.height, 0:RENDER.width]
    for cam in range(6):
        d = depth[cam]
        m = d > 0
        k = rig.intrinsics64[cam]
        pts = np.stack([(u[m] - k[0, 2]) / k[0, 0] * d[m], (v[m] - k[1, 2]) / k[1, 1] * d[m], d[m], np.ones(m.sum())])
        world = pose @ rig.cam_to_ego[cam] @ pts
        np.testing.assert_allclose(world[2], 0.0, atol=2e-3 * d[m].max())
        # and back: global -> camera gives the same depth
        back = rigid_inverse(pose @ rig.cam_to_ego[cam]) @ world
        np.testing.assert_allclose(back[2], d[m], rtol=1e-6)
