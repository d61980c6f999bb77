"""Vectorised numpy ray caster for the camera rig.

Every pixel casts one ray (through its centre, see ``camera``) against

* the ground plane z = 0, coloured from the road map's surface raster (asphalt, lane
  markings, curbs, sidewalks, grass) with a small tiled noise texture, and
* oriented 3D boxes standing on the ground (vehicles, pedestrians, buildings), tested
  with the slab method, only for the pixels inside each box's projected bounding
  rectangle, so the cost grows with the covered image area, not with
  pixels x boxes.

The nearest hit wins. Boxes are shaded by ``ambient + diffuse * max(0, n . sun)`` with
per-style face textures (windows, tyres, shirts), everything is hazed with distance,
and rays that hit nothing show a sky gradient.

Depth maps hold the distance along the camera's optical axis (camera z, metres) of the
surface seen by each pixel; **sky pixels have depth 0**.
"""

from __future__ import annotations

import numpy as np

from .camera import CameraRig
from .config import RenderConfig
from .population import STYLE_BUILDING, STYLE_PEDESTRIAN, STYLE_VEHICLE, Boxes
from .roads import RoadMap

SURFACE_COLOURS = np.array(
    [[72, 112, 52], [168, 165, 158], [195, 193, 187], [80, 80, 84], [228, 228, 222], [218, 178, 48], [90, 90, 90]],
    dtype=np.float32)
SURFACE_NOISE = np.array([0.16, 0.06, 0.04, 0.09, 0.03, 0.03, 0.0], dtype=np.float32)
SKY_HORIZON = np.array([205, 214, 228], dtype=np.float32)
SKY_ZENITH = np.array([92, 138, 205], dtype=np.float32)
AMBIENT, DIFFUSE = 0.58, 0.42
NEAR_M = 0.05
# The 12 edges of a box, as corner index pairs (corners ordered by bits: x, y, z).
BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])


def default_sun(azimuth_rad: float = 0.8, elevation_rad: float = 0.9) -> np.ndarray:
    """Unit vector towards the sun in the global frame."""
    return np.array([np.cos(elevation_rad) * np.cos(azimuth_rad),
                     np.cos(elevation_rad) * np.sin(azimuth_rad), np.sin(elevation_rad)])


# Face texture palette (index 0 = the box's own colour).
_TEX_BASE, _TEX_GLASS, _TEX_TYRE, _TEX_TROUSERS, _TEX_SKIN, _TEX_WINDOW, _TEX_ROOF = range(7)
TEXTURE_COLOURS = np.array(
    [[0, 0, 0], [52, 62, 78], [38, 38, 40], [48, 50, 66], [196, 158, 128], [62, 76, 96], [112, 110, 106]],
    dtype=np.float32)


class Renderer:
    """Renders RGB images and depth maps of the rig at one ego pose.

    Arrays are kept flat over (camera, row, column) and per component, which keeps
    numpy's per-element cost low; a frame is a few dozen whole-image operations plus
    the box pass.

    Args:
        rig: calibration at the image size to render.
        road_map: ground surfaces; ``None`` renders plain grass everywhere.
        config: ray-casting limits and haze.
        sun: unit vector towards the sun, global frame.
    """

    def __init__(self, rig: CameraRig, road_map: RoadMap | None, config: RenderConfig,
                 sun: np.ndarray | None = None) -> None:
        self.rig, self.road_map, self.config = rig, road_map, config
        self.sun = (default_sun() if sun is None else np.asarray(sun, dtype=np.float64)).astype(np.float32)
        n, h, w = len(rig), rig.height, rig.width
        k = rig.intrinsics64
        x = (np.arange(w)[None, None, :] - k[:, 0, 2, None, None]) / k[:, 0, 0, None, None]  # (N, 1, W)
        y = (np.arange(h)[None, :, None] - k[:, 1, 2, None, None]) / k[:, 1, 1, None, None]  # (N, H, 1)
        x, y = np.broadcast_arrays(x, y)
        # rays with camera-z = 1, so the ray parameter t of a hit *is* its depth
        rot = rig.cam_to_ego[:, :3, :3, None, None]  # (N, 3, 3, 1, 1)
        ego = rot[:, :, 0] * x[:, None] + rot[:, :, 1] * y[:, None] + rot[:, :, 2]  # (N, 3, H, W)
        self._ray_ego = [np.ascontiguousarray(ego[:, i].reshape(-1), dtype=np.float32) for i in range(3)]
        norm = np.sqrt(sum(c.astype(np.float64) ** 2 for c in self._ray_ego))
        self._inv_norm = (1.0 / norm).astype(np.float32)  # rotation invariant, for the sky
        # fixed tiled texture (part of the renderer, the same for every world)
        noise = np.random.default_rng(20240601).standard_normal((64, 64)).astype(np.float32)
        noise = (noise + np.roll(noise, 1, 0) + np.roll(noise, 1, 1) + np.roll(noise, (1, 1), (0, 1))) / 4.0
        self._noise = noise / np.abs(noise).max()
        self._ground_shade = AMBIENT + DIFFUSE * float(max(self.sun[2], 0.0))

    def render(self, ego_to_global: np.ndarray, boxes: Boxes | None) -> tuple[np.ndarray, np.ndarray]:
        """Images (N, H, W, 3) uint8 RGB and depth (N, H, W) float32 (0 = sky)."""
        n, h, w = len(self.rig), self.rig.height, self.rig.width
        hw = h * w
        pose = np.asarray(ego_to_global, dtype=np.float64)
        r = pose[:3, :3].astype(np.float32)
        ex, ey, ez = self._ray_ego
        dx = r[0, 0] * ex + r[0, 1] * ey + r[0, 2] * ez  # (N*H*W,) global ray directions
        dy = r[1, 0] * ex + r[1, 1] * ey + r[1, 2] * ez
        dz = r[2, 0] * ex + r[2, 1] * ey + r[2, 2] * ez
        origins = self.rig.cam_to_ego[:, :3, 3] @ pose[:3, :3].T + pose[:3, 3]  # (N, 3) float64

        # --- ground plane z = 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = (-origins[:, 2, None].astype(np.float32) / dz.reshape(n, hw)).reshape(-1)
        ground = (dz < -1e-6) & (t_ground <= self.config.max_ground_distance_m)
        depth = np.where(ground, t_ground, np.float32(np.inf))
        colour = np.zeros((n * hw, 3), dtype=np.float32)
        gi = np.flatnonzero(ground)
        cam = gi // hw
        tg = t_ground[gi]
        gx = origins[cam, 0].astype(np.float32) + tg * dx[gi]
        gy = origins[cam, 1].astype(np.float32) + tg * dy[gi]
        colour[gi] = self._ground_colour(gx, gy)

        # --- boxes
        if boxes is not None and len(boxes):
            world_from_cam = pose[:3, :3] @ self.rig.cam_to_ego[:, :3, :3]  # (N, 3, 3)
            self._cast_boxes(boxes, (dx, dy, dz), origins, world_from_cam, depth, colour)

        # --- haze, then sky
        sky = ~np.isfinite(depth)
        haze = np.exp(np.where(sky, np.float32(0.0), depth) * np.float32(-1.0 / self.config.fog_distance_m))
        colour *= haze[:, None]
        colour += SKY_HORIZON * (1.0 - haze)[:, None]
        si = np.flatnonzero(sky)
        elevation = np.clip(dz[si] * self._inv_norm[si], 0.0, 1.0) ** 0.6
        colour[si] = SKY_HORIZON + (SKY_ZENITH - SKY_HORIZON) * elevation[:, None]
        depth[si] = 0.0
        colour += 0.5
        image = np.clip(colour, 0, 255, out=colour).astype(np.uint8).reshape(n, h, w, 3)
        return image, depth.reshape(n, h, w)

    # ------------------------------------------------------------------ parts

    def _ground_colour(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Shaded ground colour (P, 3) at global ground points."""
        m = self.road_map
        if m is None:
            col = np.floor(x * 10.0).astype(np.int64)
            row = np.floor(y * 10.0).astype(np.int64)
            surf = np.zeros(x.shape, dtype=np.int64)
        else:
            inv = np.float32(1.0 / m.resolution)
            col = np.floor((x - np.float32(m.origin[0])) * inv).astype(np.int64)
            row = np.floor((y - np.float32(m.origin[1])) * inv).astype(np.int64)
            rows, cols = m.surface.shape
            inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
            surf = m.surface.reshape(-1).take(np.where(inside, row * cols + col, 0))
            surf[~inside] = 0
        noise = self._noise.reshape(-1).take(((row & 63) << 6) | (col & 63))
        tex = (1.0 + SURFACE_NOISE.take(surf) * noise) * self._ground_shade
        return SURFACE_COLOURS.take(surf, axis=0) * tex[:, None]

    def _cast_boxes(self, boxes: Boxes, rays: tuple[np.ndarray, np.ndarray, np.ndarray], origins: np.ndarray,
                    world_from_cam: np.ndarray, depth: np.ndarray, colour: np.ndarray) -> None:
        """Intersect rays with boxes inside their projected rectangles; update depth/colour in place."""
        n, h, w = len(self.rig), self.rig.height, self.rig.width
        centre = boxes.centre.astype(np.float64)
        size = boxes.size.astype(np.float64)
        radius = 0.5 * np.hypot(size[:, 0], size[:, 1])
        ego_xy = origins[:, :2].mean(axis=0)
        idx = np.flatnonzero(np.hypot(*(centre - ego_xy).T) - radius < self.config.max_box_distance_m)
        if idx.size == 0:
            return
        centre, size = centre[idx], size[idx]
        cos, sin = np.cos(boxes.heading[idx]), np.sin(boxes.heading[idx])

        # projected bounding rectangle of each near-clipped box, per (camera, box)
        bits = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64)
        local = (bits - [0.5, 0.5, 0.0]) * size[:, None, :]  # (B, 8, 3), z from 0 to the top
        corners = np.stack([centre[:, None, 0] + local[..., 0] * cos[:, None] - local[..., 1] * sin[:, None],
                            centre[:, None, 1] + local[..., 0] * sin[:, None] + local[..., 1] * cos[:, None],
                            local[..., 2]], axis=-1)
        cam = np.einsum("nbcj,nji->nbci", corners[None] - origins[:, None, None], world_from_cam)  # (N, B, 8, 3)
        front = cam[..., 2] >= NEAR_M
        pa, pb = cam[:, :, BOX_EDGES[:, 0]], cam[:, :, BOX_EDGES[:, 1]]  # (N, B, 12, 3)
        za, zb = pa[..., 2], pb[..., 2]
        crosses = (za >= NEAR_M) != (zb >= NEAR_M)  # edges cut by the near plane
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(crosses, (NEAR_M - za) / (zb - za), 0.0)
        pts = np.concatenate([cam, pa + f[..., None] * (pb - pa)], axis=2)  # (N, B, 20, 3)
        valid = np.concatenate([front, crosses], axis=2)
        k = self.rig.intrinsics64
        zs = np.maximum(pts[..., 2], NEAR_M)
        uu = k[:, 0, 0, None, None] * pts[..., 0] / zs + k[:, 0, 2, None, None]
        vv = k[:, 1, 1, None, None] * pts[..., 1] / zs + k[:, 1, 2, None, None]
        big = 1e9
        u0 = np.clip(np.ceil(np.where(valid, uu, big).min(axis=2)) - 1, 0, w).astype(np.int64)
        u1 = np.clip(np.floor(np.where(valid, uu, -big).max(axis=2)) + 2, 0, w).astype(np.int64)
        v0 = np.clip(np.ceil(np.where(valid, vv, big).min(axis=2)) - 1, 0, h).astype(np.int64)
        v1 = np.clip(np.floor(np.where(valid, vv, -big).max(axis=2)) + 2, 0, h).astype(np.int64)
        bw, bh = u1 - u0, v1 - v0
        area = np.where(front.any(axis=2) & (bw > 0) & (bh > 0), bw * bh, 0)  # (N, B)
        cams, bxs = np.nonzero(area)
        if cams.size == 0:
            return

        # one entry per (pixel, box) pair; pairs of one (camera, box) are contiguous
        counts = area[cams, bxs]
        offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        cw = np.repeat(bw[cams, bxs], counts)
        pix = np.repeat(cams * (h * w) + v0[cams, bxs] * w + u0[cams, bxs], counts) + (offset // cw) * w + offset % cw

        def per_pair(values: np.ndarray) -> np.ndarray:
            return np.repeat(values.astype(np.float32), counts)

        c, s = per_pair(cos[bxs]), per_pair(sin[bxs])
        rel = origins[cams] - np.concatenate([centre[bxs], 0.5 * size[bxs, 2:3]], axis=1)  # camera - box centre
        o_box = np.stack([rel[:, 0] * cos[bxs] + rel[:, 1] * sin[bxs], -rel[:, 0] * sin[bxs] + rel[:, 1] * cos[bxs],
                          rel[:, 2]], axis=1)  # (C, 3) camera in the box frame
        half_c = 0.5 * size[bxs]  # (C, 3)
        wx, wy, wz = (r[pix] for r in rays)
        lx = wx * c + wy * s  # ray direction in the box frame
        ly = wy * c - wx * s
        slabs = []
        with np.errstate(divide="ignore", invalid="ignore"):  # axis-parallel rays: +-inf, handled by min/max
            for a, d in enumerate((lx, ly, wz)):
                inv = 1.0 / d
                ta = per_pair(-half_c[:, a] - o_box[:, a]) * inv
                tb = per_pair(half_c[:, a] - o_box[:, a]) * inv
                slabs.append((np.minimum(ta, tb), np.maximum(ta, tb)))
        t_near = np.maximum(np.maximum(slabs[0][0], slabs[1][0]), slabs[2][0])
        t_far = np.minimum(np.minimum(slabs[0][1], slabs[1][1]), slabs[2][1])
        hit = np.flatnonzero((t_near <= t_far) & (t_near > NEAR_M) & (t_near < depth[pix]))
        if hit.size == 0:
            return
        pix_h, t_h = pix[hit], t_near[hit]
        box_depth = np.full(depth.shape, np.inf, dtype=np.float32)
        np.minimum.at(box_depth, pix_h, t_h)
        win = hit[t_h == box_depth[pix_h]]

        # shading and face textures of the winning hits
        tnx, tny, tnz = (sl[0][win] for sl in slabs)
        t = t_near[win]
        axis = np.where((tnx >= tny) & (tnx >= tnz), 0, np.where(tny >= tnz, 1, 2))
        dirs = (lx[win], ly[win], wz[win])
        sgn = -np.sign(np.where(axis == 0, dirs[0], np.where(axis == 1, dirs[1], dirs[2])))
        cw_, sw_ = c[win], s[win]
        nx = np.where(axis == 0, cw_, np.where(axis == 1, -sw_, 0.0)) * sgn
        ny = np.where(axis == 0, sw_, np.where(axis == 1, cw_, 0.0)) * sgn
        nz = np.where(axis == 2, sgn, 0.0)
        shade = AMBIENT + DIFFUSE * np.maximum(nx * self.sun[0] + ny * self.sun[1] + nz * self.sun[2], 0.0)
        combo_w = np.searchsorted(np.cumsum(counts), win, side="right")  # (camera, box) of each winner
        # hit point measured from the box's corner (x, y) and from the ground (z)
        hit = [(o_box[:, i] + half_c[:, i]).astype(np.float32).take(combo_w) + t * dirs[i] for i in range(3)]
        height = (2.0 * half_c[:, 2]).astype(np.float32).take(combo_w)
        box_of = idx[bxs].take(combo_w)
        tex = self._face_texture(boxes.style.take(box_of), axis, hit[0], hit[1], hit[2], height)
        # one palette: the textures, then every box's own colour
        palette = np.concatenate([TEXTURE_COLOURS, boxes.colour.astype(np.float32)])
        col = palette.take(np.where(tex == _TEX_BASE, len(TEXTURE_COLOURS) + box_of, tex), axis=0)
        col *= shade[:, None]
        where = pix[win]
        colour[where] = col
        depth[where] = t

    @staticmethod
    def _face_texture(style: np.ndarray, axis: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                      height: np.ndarray) -> np.ndarray:
        """Texture index (``_TEX_*``) at hit points given from a box's corner (x, y, z >= 0)."""
        side = axis != 2
        rel = z / height
        veh = style == STYLE_VEHICLE
        tex = np.where(veh & side & (rel > 0.58) & (rel < 0.9), _TEX_GLASS, _TEX_BASE)
        tex = np.where(veh & (z < 0.33), _TEX_TYRE, tex)
        ped = style == STYLE_PEDESTRIAN
        tex = np.where(ped, np.where(rel < 0.47, _TEX_TROUSERS, np.where(rel > 0.86, _TEX_SKIN, _TEX_BASE)), tex)
        bld = style == STYLE_BUILDING
        along = np.mod(np.where(axis == 0, y, x), 3.0)
        floor = np.mod(z, 3.2)
        window = side & (floor > 1.0) & (floor < 2.3) & (along > 0.7) & (along < 2.2) & (z > 0.8)
        tex = np.where(bld, np.where(side, np.where(window, _TEX_WINDOW, _TEX_BASE), _TEX_ROOF), tex)
        return tex
