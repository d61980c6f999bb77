"""ResWorld: the offline network as the composition of its three stages.

The state_dict has the released top-level prefixes (``img_backbone``, ``img_neck``,
``img_view_transformer``, ``pre_process_net``, ``img_bev_encoder_backbone``,
``img_bev_encoder_neck``, ``pts_bbox_head``). ``image_stage`` and ``bev_stage`` are
views built on access over those same submodules (``head`` is ``pts_bbox_head``),
so the service's stage-by-stage path and :meth:`ResWorld.forward` run one code,
and ``.to()``, ``.train()``, ``.parameters()`` and ``state_dict()`` are plain
``nn.Module`` behaviour over the registered submodules.
"""

from __future__ import annotations

import torch
from torch import nn

from model.bev_stage import BevStage
from model.config import ResWorldConfig
from model.head import HeadOutputs, ResWorldHead
from model.image_stage import ImageStage


def rigid_inverse(t: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid (..., 4, 4) transforms: [R^T, -R^T t]."""
    rot = t[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(t)
    out[..., :3, :3] = rot
    out[..., :3, 3] = -(rot @ t[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def frame_transforms(ego_to_global: torch.Tensor, cam_to_ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per frame: frame ego -> current ego (B, T, 4, 4) and camera -> current ego (B, T, N, 4, 4).

    Computed in float64 (released code), returned as float32.
    """
    poses = ego_to_global.to(torch.float64)
    rel = rigid_inverse(poses[:, :1]) @ poses  # inv(E_t) @ E_f
    cams = rel[:, :, None] @ cam_to_ego.to(torch.float64)
    return rel.to(torch.float32), cams.to(torch.float32)


class ResWorld(nn.Module):
    """The planner. ``forward`` takes k + 1 frames; the stages take one frame each.

    Args:
        cfg: network config (``model.config``).
    """

    def __init__(self, cfg: ResWorldConfig):
        super().__init__()
        self.cfg = cfg
        image, bev = ImageStage.build(cfg), BevStage.build(cfg)
        self.img_backbone = image.img_backbone
        self.img_neck = image.img_neck
        self.img_view_transformer = image.img_view_transformer
        self.pre_process_net = bev.pre_process_net
        self.img_bev_encoder_backbone = bev.img_bev_encoder_backbone
        self.img_bev_encoder_neck = bev.img_bev_encoder_neck
        self.pts_bbox_head = ResWorldHead(cfg)
        # constants of the stages (non-persistent buffers: no state_dict entries)
        self.image_normalise = image.normalise
        self.bev_grid = bev.grid

    @property
    def head(self) -> ResWorldHead:
        return self.pts_bbox_head

    @property
    def image_stage(self) -> ImageStage:
        """The image stage as a view over this model's submodules (a new light wrapper per access)."""
        stage = ImageStage(self.cfg, self.img_backbone, self.img_neck, self.img_view_transformer, self.image_normalise)
        stage.training = self.training  # the wrapper's own flag only; its submodules keep theirs
        return stage

    @property
    def bev_stage(self) -> BevStage:
        """The BEV stage as a view over this model's submodules (a new light wrapper per access)."""
        stage = BevStage(
            self.cfg, self.pre_process_net, self.img_bev_encoder_backbone, self.img_bev_encoder_neck, self.bev_grid
        )
        stage.training = self.training
        return stage

    def encode_frames(
        self,
        images: torch.Tensor,  # (B, T, N, H, W, 3) uint8
        intrinsics: torch.Tensor,  # (B, T, N, 3, 3)
        cam_to_ego: torch.Tensor,  # (B, T, N, 4, 4)
        post_rot: torch.Tensor,  # (B, T, N, 3, 3)
        post_tran: torch.Tensor,  # (B, T, N, 3)
        ego_to_global: torch.Tensor,  # (B, T, 4, 4) float64
        history_grad: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Image and bev stages for every frame -> bev (B, T, E, Hb, Wb), depth (B, T, N, D, Hf, Wf), frame_to_current.

        ``history_grad=False`` encodes the history frames without gradient, as the
        released training does (a third of the backward cost at k = 2).
        """
        t = images.shape[1]
        flags = self.cfg.flags
        frame_to_current, cam_to_current = frame_transforms(ego_to_global, cam_to_ego)
        bevs, depths = [], []
        image_stage, bev_stage = self.image_stage, self.bev_stage
        # one stage call per frame, exactly as the service runs them on a stream
        for f in range(t):
            # released quirk: the camera vector uses the current frame's extrinsics for every frame
            cam_vec = cam_to_ego[:, 0] if flags.camera_vector == "key" else cam_to_ego[:, f]
            target = cam_to_current[:, f] if flags.temporal_mode == "project" else cam_to_ego[:, f]
            with torch.set_grad_enabled(torch.is_grad_enabled() and (history_grad or f == 0)):
                img = image_stage(images[:, f], intrinsics[:, f], cam_vec, post_rot[:, f], post_tran[:, f])
                bevs.append(bev_stage(img.frustum, intrinsics[:, f], target, post_rot[:, f], post_tran[:, f]).bev)
            depths.append(img.depth)
        return torch.stack(bevs, 1), torch.stack(depths, 1), frame_to_current

    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        post_rot: torch.Tensor,
        post_tran: torch.Tensor,
        ego_to_global: torch.Tensor,
        can_bus: torch.Tensor,  # (B, T, 18)
        command: torch.Tensor,  # (B,) int64
    ) -> HeadOutputs:
        bev, _, frame_to_current = self.encode_frames(images, intrinsics, cam_to_ego, post_rot, post_tran, ego_to_global)
        warp = frame_to_current if self.cfg.flags.temporal_mode == "warp" else None
        return self.head(bev, can_bus, command, warp)
