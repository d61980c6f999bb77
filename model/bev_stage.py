"""BEV stage: one frame's frustum features -> that frame's BEV embedding.

Reference sections 1.1, 2.4-2.6, 4.3 (BEV sampling) and 4.4: a Cartesian grid of
ground points in the *target* ego frame is projected into every camera; each
camera's frustum image (depth x column) is sampled there and the cameras are
summed; then ``pre_process_net`` and the BEV encoder (``img_bev_encoder_backbone``
+ ``img_bev_encoder_neck``) give the head's embedding at half the grid resolution.

The target frame is the caller's choice: the current ego frame (``project`` mode,
history cameras are motion-compensated here) or the frame's own ego (``warp``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from model import sampling
from model.config import ResWorldConfig
from model.resnet import BasicBlock


class BevOutputs(NamedTuple):
    bev: torch.Tensor  # (B, E, Hb, Wb)


def bev_grid_points(cfg: ResWorldConfig, rows: int, cols: int) -> torch.Tensor:
    """Cell centres (rows, cols, 2) as ego (x, y): rows follow y, columns follow x."""
    (x0, x1), (y0, y1) = cfg.bev.x_range, cfg.bev.y_range
    xs = x0 + (torch.arange(cols, dtype=torch.float64) + 0.5) * ((x1 - x0) / cols)
    ys = y0 + (torch.arange(rows, dtype=torch.float64) + 0.5) * ((y1 - y0) / rows)
    grid = torch.stack([xs[None, :].expand(rows, cols), ys[:, None].expand(rows, cols)], dim=-1)
    return grid.to(torch.float32)


class BevBlockStage(nn.Module):
    """Released CustomResNet: stages of BasicBlocks; block 0 downsamples with a plain 3x3 conv."""

    def __init__(self, cin: int, channels: list[int], blocks: list[int], strides: list[int]):
        super().__init__()
        layers = []
        for cout, count, stride in zip(channels, blocks, strides):
            first = BasicBlock(cin, cout, stride, downsample=nn.Conv2d(cin, cout, 3, stride, 1))
            layers.append(nn.Sequential(first, *[BasicBlock(cout, cout) for _ in range(count - 1)]))
            cin = cout
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return feats


class FPNLSS(nn.Module):
    """Released FPN_LSS: upsample the deepest map x4, concat with the first, convs."""

    def __init__(self, cin: int, cout: int, mid: int):
        super().__init__()
        # released: mid = 2 * cout (channels_factor = 2, because extra_upsample is set)
        self.conv = nn.Sequential(
            nn.Conv2d(cin, mid, 3, padding=1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, padding=1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
        )  # fmt: skip
        self.up2 = nn.Sequential(
            nn.Upsample(scale_factor=1, mode="bilinear", align_corners=True),
            nn.Conv2d(mid, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 1, padding=0),
        )  # fmt: skip

    def forward(self, first: torch.Tensor, deepest: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(deepest, size=first.shape[-2:], mode="bilinear", align_corners=True)
        x = self.conv(torch.cat([first, up], dim=1))
        # up2[0] upsamples by 1 with align_corners=True: the identity, skipped
        for module in list(self.up2)[1:]:
            x = module(x)
        return x


class BevGrid(nn.Module):
    """The BEV cell centres ``points`` (rows, cols, 2), ego (x, y) in metres.

    A constant (non-persistent buffer, no state_dict entry), as a module so that
    ``.to()`` moves it with the model.
    """

    def __init__(self, cfg: ResWorldConfig):
        super().__init__()
        self.register_buffer("points", bev_grid_points(cfg, cfg.bev.rows, cfg.bev.cols), persistent=False)


class BevStage(nn.Module):
    """frustum (B, N, C, D, Wf) + calibration into a target frame -> bev (B, E, Hb, Wb).

    The stage runs the modules it is given: :class:`model.network.ResWorld` passes
    its own (released names), so its ``bev_stage`` is a view over the model's
    weights; :meth:`build` makes a stage with new modules.

    Args:
        cfg: network config; ``cfg.bev`` sets the grid and channels.
        pre_process_net: BasicBlocks at full grid resolution.
        img_bev_encoder_backbone: the three-stage BEV ResNet.
        img_bev_encoder_neck: FPN-LSS merge to the head's embedding.
        grid: the BEV cell centres.
    """

    def __init__(
        self,
        cfg: ResWorldConfig,
        pre_process_net: BevBlockStage,
        img_bev_encoder_backbone: BevBlockStage,
        img_bev_encoder_neck: FPNLSS,
        grid: BevGrid,
    ):
        super().__init__()
        self.cfg = cfg
        self.pre_process_net = pre_process_net
        self.img_bev_encoder_backbone = img_bev_encoder_backbone
        self.img_bev_encoder_neck = img_bev_encoder_neck
        self.grid = grid

    @classmethod
    def build(cls, cfg: ResWorldConfig) -> "BevStage":
        """A stage with freshly initialised modules."""
        c, bc = cfg.image.context_channels, cfg.bev
        return cls(
            cfg,
            BevBlockStage(c, [c], [bc.pre_process_blocks], [1]),
            BevBlockStage(c, list(bc.encoder_channels), [2, 2, 2], [2, 2, 2]),
            FPNLSS(bc.encoder_channels[0] + bc.encoder_channels[2], bc.embed_dims, bc.neck_mid_channels),
            BevGrid(cfg),
        )

    def sampling_grid(
        self, intrinsics: torch.Tensor, cam_to_target: torch.Tensor, post_rot: torch.Tensor, post_tran: torch.Tensor
    ) -> torch.Tensor:
        """Normalised (column, depth) coordinates of every BEV point per camera, (B*N, rows, cols, 2)."""
        ic = self.cfg.image
        b, n = intrinsics.shape[:2]
        points = self.grid.points
        rows, cols = points.shape[:2]
        pts = torch.cat([points, torch.zeros_like(points[..., :1])], -1).reshape(1, 1, -1, 3)
        rot = cam_to_target[..., :3, :3]
        trans = cam_to_target[..., :3, 3]
        # camera coords: R^T (p - t); R is rigid, so R^-1 = R^T
        cam = (pts - trans[:, :, None, :]) @ rot  # (B, N, P, 3)
        img = cam @ intrinsics.transpose(-1, -2)  # K q
        depth = img[..., 2:3]
        uv = img[..., 0:2] / depth.clamp(min=1e-5)
        uvd = torch.cat([uv, depth], -1) @ post_rot.transpose(-1, -2) + post_tran[:, :, None, :]
        _, wf = ic.feature_size
        gx = (uvd[..., 0] / ic.downsample) / wf * 2.0 - 1.0
        gy = ((uvd[..., 2] - ic.depth_min) / ic.depth_step) / ic.depth_bins * 2.0 - 1.0
        return torch.stack([gx, gy], -1).reshape(b * n, rows, cols, 2)

    def forward(
        self,
        frustum: torch.Tensor,  # (B, N, C, D, Wf)
        intrinsics: torch.Tensor,  # (B, N, 3, 3)
        cam_to_target: torch.Tensor,  # (B, N, 4, 4)
        post_rot: torch.Tensor,  # (B, N, 3, 3)
        post_tran: torch.Tensor,  # (B, N, 3)
    ) -> BevOutputs:
        b, n, c, d, wf = frustum.shape
        grid = self.sampling_grid(intrinsics, cam_to_target, post_rot, post_tran)
        sampled = sampling.bilinear_sample(frustum.reshape(b * n, c, d, wf), grid)  # (BN, C, rows, cols)
        bev = sampled.reshape(b, n, c, *sampled.shape[-2:]).sum(1)  # sum over cameras
        bev = self.pre_process_net(bev)[0]
        feats = self.img_bev_encoder_backbone(bev)
        return BevOutputs(bev=self.img_bev_encoder_neck(feats[0], feats[2]))
