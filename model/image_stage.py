"""Image stage: cameras -> per-camera frustum features (depth x context, height-collapsed).

Follows the released code (reference sections 2.1-2.3, 4.2-4.3): ResNet backbone,
CustomFPN to one stride-16 map, the camera-aware DepthNet of RCSample (BN1d over a
27-entry camera vector, SE gates, 3 BasicBlocks + ASPP, depth softmax) and the
ray-column collapse ``frustum[n, c, k, w] = sum_h P[n, k, h, w] * ctx[n, c, h, w]``.

Top-level module names are the released prefixes ``img_backbone``, ``img_neck`` and
``img_view_transformer`` so that checkpoints load key for key.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from model.blocks import ConvModule, Mlp
from model.config import ResWorldConfig
from model.resnet import BasicBlock, ResNet


class ImageOutputs(NamedTuple):
    frustum: torch.Tensor  # (B, N, C, D, Wf)
    depth: torch.Tensor  # (B, N, D, Hf, Wf) depth probabilities


class CustomFPN(nn.Module):
    """Two lateral 1x1 convs, nearest top-down merge, one 3x3 output conv (level 0)."""

    def __init__(self, in_channels: list[int], out_channels: int):
        super().__init__()
        self.lateral_convs = nn.ModuleList(ConvModule(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList([ConvModule(out_channels, out_channels, 3, padding=1)])

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        laterals = [conv(f) for conv, f in zip(self.lateral_convs, feats)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest")
        return self.fpn_convs[0](laterals[0])


class SELayer(nn.Module):
    """Gate ``x`` by a vector: ``x * sigmoid(expand(relu(reduce(s))))`` (1x1 convs)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv_reduce = nn.Conv2d(channels, channels, 1, bias=True)
        self.conv_expand = nn.Conv2d(channels, channels, 1, bias=True)

    def forward(self, x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(self.conv_expand(F.relu(self.conv_reduce(s))))


class _ASPPModule(nn.Module):
    def __init__(self, cin: int, cout: int, kernel: int, padding: int, dilation: int):
        super().__init__()
        self.atrous_conv = nn.Conv2d(cin, cout, kernel, padding=padding, dilation=dilation, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.atrous_conv(x)))


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: 1x1, three dilated 3x3 and a pooled branch."""

    def __init__(self, inplanes: int, mid: int, dilations: tuple[int, int, int]):
        super().__init__()
        self.aspp1 = _ASPPModule(inplanes, mid, 1, 0, 1)
        self.aspp2 = _ASPPModule(inplanes, mid, 3, dilations[0], dilations[0])
        self.aspp3 = _ASPPModule(inplanes, mid, 3, dilations[1], dilations[1])
        self.aspp4 = _ASPPModule(inplanes, mid, 3, dilations[2], dilations[2])
        self.global_avg_pool = nn.Sequential(
            nn.AdaptiveAvgPool2d(1), nn.Conv2d(inplanes, mid, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU()
        )
        self.conv1 = nn.Conv2d(5 * mid, inplanes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(inplanes)
        self.dropout = nn.Dropout(0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = self.global_avg_pool(x)
        # bilinear, align_corners=True from 1x1 is a broadcast; expand avoids a Resize node
        pooled = pooled.expand(-1, -1, x.shape[2], x.shape[3])
        x = torch.cat([self.aspp1(x), self.aspp2(x), self.aspp3(x), self.aspp4(x), pooled], dim=1)
        return self.dropout(F.relu(self.bn1(self.conv1(x))))


class DepthNet(nn.Module):
    """Camera-aware depth and context net (BEVDepth style, released ``depth_net``)."""

    def __init__(self, cfg: ResWorldConfig):
        super().__init__()
        ic = cfg.image
        mid = ic.neck_channels
        self.reduce_conv = nn.Sequential(nn.Conv2d(mid, mid, 3, padding=1, bias=True), nn.BatchNorm2d(mid), nn.ReLU())
        self.context_conv = nn.Conv2d(mid, ic.context_channels, 1)
        self.bn = nn.BatchNorm1d(ic.camera_vector_dim)
        self.depth_mlp = Mlp(ic.camera_vector_dim, mid, mid)
        self.depth_se = SELayer(mid)
        self.context_mlp = Mlp(ic.camera_vector_dim, mid, mid)
        self.context_se = SELayer(mid)
        self.depth_conv = nn.Sequential(
            BasicBlock(mid, mid), BasicBlock(mid, mid), BasicBlock(mid, mid), ASPP(mid, ic.aspp_mid_channels, ic.aspp_dilations)
        )
        self.depth_head = nn.Conv2d(mid, ic.depth_bins, 1)

    def forward(self, x: torch.Tensor, camera_vector: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (M, mid, Hf, Wf), camera_vector (M, 27) -> depth logits (M, D, Hf, Wf), context (M, C, Hf, Wf)."""
        m = self.bn(camera_vector)
        x = self.reduce_conv(x)
        context = self.context_se(x, self.context_mlp(m)[..., None, None])
        context = self.context_conv(context)
        depth = self.depth_se(x, self.depth_mlp(m)[..., None, None])
        depth = self.depth_head(self.depth_conv(depth))
        return depth, context


class ViewTransformer(nn.Module):
    """Holds the depth net under the released name ``img_view_transformer.depth_net``.

    The released RCSample also owns three ModuleLists that are empty at one scale;
    they are kept so that the module tree matches. The BEV sampling half of RCSample
    has no parameters and runs in the bev stage.
    """

    def __init__(self, cfg: ResWorldConfig):
        super().__init__()
        self.depth_net = DepthNet(cfg)
        self.context_convs = nn.ModuleList()
        self.depth_upconvs = nn.ModuleList()
        self.depth_convs = nn.ModuleList()


def camera_vector(
    intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, post_rot: torch.Tensor, post_tran: torch.Tensor
) -> torch.Tensor:
    """The depth net's 27-entry camera vector (reference 4.2 step 5), shape (..., 27).

    [fx, fy, cx, cy, post_rot00, post_rot01, post_tran0, post_rot10, post_rot11,
    post_tran1, bda00, bda01, bda10, bda11, bda22, cam_to_ego[:3, :4] row-major];
    bda (BEV augmentation) is the identity here.
    """
    k = intrinsics
    one, zero = torch.ones_like(k[..., 0, 0:1]), torch.zeros_like(k[..., 0, 0:1])
    bda = torch.cat([one, zero, zero, one, one], dim=-1)  # 00, 01, 10, 11, 22 of the identity
    parts = [
        k[..., 0, 0:1], k[..., 1, 1:2], k[..., 0, 2:3], k[..., 1, 2:3],
        post_rot[..., 0, 0:2], post_tran[..., 0:1], post_rot[..., 1, 0:2], post_tran[..., 1:2],
        bda,
        cam_to_ego[..., :3, :4].flatten(-2),
    ]  # fmt: skip
    return torch.cat(parts, dim=-1)


class ImageNormalise(nn.Module):
    """(M, H, W, 3) uint8 RGB -> (M, 3, H, W) float32 network input.

    Holds constants only (non-persistent buffers, no state_dict entries), as
    modules so that ``.to()`` moves them with the model.
    """

    def __init__(self, cfg: ResWorldConfig):
        super().__init__()
        ic = cfg.image
        self.channel_order = [2, 1, 0] if ic.bgr else [0, 1, 2]
        # mean/std apply position-wise after the channel swap (mmcv imnormalize quirk)
        self.register_buffer("mean", torch.tensor(ic.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(ic.std).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).to(torch.float32)
        if self.channel_order != [0, 1, 2]:
            x = x[:, self.channel_order]
        return (x - self.mean) / self.std


class ImageStage(nn.Module):
    """images (B, N, H, W, 3) uint8 RGB + calibration -> frustum features.

    The stage runs the modules it is given: :class:`model.network.ResWorld` passes
    its own (released names), so its ``image_stage`` is a view over the model's
    weights; :meth:`build` makes a stage with new modules.

    Args:
        cfg: network config; ``cfg.image`` sets sizes and normalisation.
        img_backbone: ResNet trunk (strides 16 and 32 out).
        img_neck: CustomFPN to one stride-16 map.
        img_view_transformer: holds the DepthNet.
        normalise: uint8 RGB -> network input.
    """

    def __init__(
        self,
        cfg: ResWorldConfig,
        img_backbone: ResNet,
        img_neck: CustomFPN,
        img_view_transformer: ViewTransformer,
        normalise: ImageNormalise,
    ):
        super().__init__()
        self.cfg = cfg
        self.img_backbone = img_backbone
        self.img_neck = img_neck
        self.img_view_transformer = img_view_transformer
        self.normalise = normalise

    @classmethod
    def build(cls, cfg: ResWorldConfig) -> "ImageStage":
        """A stage with freshly initialised modules."""
        ic = cfg.image
        backbone = ResNet(ic.backbone_depth, ic.backbone_width, out_indices=(2, 3))
        neck = CustomFPN(backbone.out_channels[2:], ic.neck_channels)
        return cls(cfg, backbone, neck, ViewTransformer(cfg), ImageNormalise(cfg))

    def forward(
        self,
        images: torch.Tensor,  # (B, N, H, W, 3) uint8
        intrinsics: torch.Tensor,  # (B, N, 3, 3)
        cam_to_ego: torch.Tensor,  # (B, N, 4, 4)
        post_rot: torch.Tensor,  # (B, N, 3, 3)
        post_tran: torch.Tensor,  # (B, N, 3)
    ) -> ImageOutputs:
        b, n, h, w, _ = images.shape
        x = self.normalise(images.reshape(b * n, h, w, 3))
        feat = self.img_neck(self.img_backbone(x))  # (BN, mid, Hf, Wf)
        cam = camera_vector(intrinsics, cam_to_ego, post_rot, post_tran).reshape(b * n, -1)
        logits, context = self.img_view_transformer.depth_net(feat, cam)
        depth = logits.softmax(dim=1)  # (BN, D, Hf, Wf)
        frustum = torch.einsum("mkhw,mchw->mckw", depth, context)  # (BN, C, D, Wf)
        return ImageOutputs(
            frustum=frustum.reshape(b, n, *frustum.shape[1:]),
            depth=depth.reshape(b, n, *depth.shape[1:]),
        )
