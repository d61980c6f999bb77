"""Training objective: paper eq. (10) with the released weighting, plus depth.

* Planning: ``w * mean(|pred - gt| * mask)`` over all B x modes x steps x 2 elements
  (mmdet L1Loss, mean reduction, no avg_factor), mask = commanded mode x valid steps,
  for the prior and the final trajectory (reference section 7).
* Depth (optional): binary cross-entropy of the depth probabilities against one-hot
  bins of the minimum non-zero depth in each ``downsample`` x ``downsample`` patch,
  summed and divided by the number of foreground cells.
* Future supervision (ablation only): L1 between B_future and the next frame's BEV.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from model.config import ResWorldConfig
from model.head import HeadOutputs


class Losses(NamedTuple):
    total: torch.Tensor
    plan: torch.Tensor
    plan_prior: torch.Tensor
    depth: torch.Tensor
    future: torch.Tensor


def planning_l1(pred: torch.Tensor, gt: torch.Tensor, command: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """pred (B, M, S, 2); gt (B, S, 2) per-step offsets; command (B,); valid (B, S) -> mean L1."""
    b, m, s, _ = pred.shape
    mode_mask = F.one_hot(command, m).to(pred.dtype)  # (B, M)
    weight = mode_mask[:, :, None, None] * valid.to(pred.dtype)[:, None, :, None]
    return ((pred - gt[:, None]).abs() * weight).sum() / pred.numel()


def depth_targets(depth_maps: torch.Tensor, cfg: ResWorldConfig) -> torch.Tensor:
    """Per-patch depth bin index (..., Hf, Wf), -1 where no valid depth.

    depth_maps (..., H, W) metres, 0 = no measurement. The minimum non-zero depth of
    each patch picks the bin ``floor((d - depth_min) / depth_step)``; valid for
    ``depth_min <= d < depth_max``.
    """
    ic = cfg.image
    ds = ic.downsample
    lead = depth_maps.shape[:-2]
    h, w = depth_maps.shape[-2:]
    d = depth_maps.reshape(-1, h // ds, ds, w // ds, ds).permute(0, 1, 3, 2, 4).reshape(-1, h // ds, w // ds, ds * ds)
    d = torch.where(d > 0, d, torch.full_like(d, float("inf"))).amin(-1)
    bins = torch.floor((d - ic.depth_min) / ic.depth_step)
    ok = (d >= ic.depth_min) & (d < ic.depth_max) & torch.isfinite(d)
    bins = torch.where(ok, bins, torch.full_like(bins, -1)).long()
    return bins.reshape(*lead, h // ds, w // ds)


def depth_bce(depth_probs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """depth_probs (..., D, Hf, Wf), targets (..., Hf, Wf) bin or -1 -> sum BCE / #fg."""
    d = depth_probs.shape[-3]
    probs = depth_probs.movedim(-3, -1).reshape(-1, d)
    tgt = targets.reshape(-1)
    fg = tgt >= 0
    if not bool(fg.any()):
        return depth_probs.sum() * 0.0
    onehot = F.one_hot(tgt[fg], d).to(probs.dtype)
    bce = F.binary_cross_entropy(probs[fg].clamp(1e-6, 1 - 1e-6), onehot, reduction="sum")
    return bce / fg.sum().clamp(min=1)


def resworld_loss(
    cfg: ResWorldConfig,
    outputs: HeadOutputs,
    gt_future: torch.Tensor,  # (B, S, 2) per-step offsets
    command: torch.Tensor,  # (B,)
    valid: torch.Tensor,  # (B, S) bool
    depth_probs: torch.Tensor | None = None,  # (B, N, D, Hf, Wf) current frame
    depth_maps: torch.Tensor | None = None,  # (B, N, H, W)
    next_bev: torch.Tensor | None = None,  # (B, E, Hb, Wb), future supervision
    next_valid: torch.Tensor | None = None,  # (B,) bool: a next frame exists
) -> Losses:
    lc = cfg.loss
    plan = lc.plan_weight * planning_l1(outputs.final_trajectory, gt_future, command, valid)
    prior = lc.prior_weight * planning_l1(outputs.prior_trajectory, gt_future, command, valid)
    zero = plan.new_zeros(())
    depth = zero
    if depth_probs is not None and depth_maps is not None and lc.depth_weight > 0:
        depth = lc.depth_weight * depth_bce(depth_probs, depth_targets(depth_maps, cfg))
    future = zero
    if cfg.flags.future_supervision and next_bev is not None:
        err = (outputs.bev_future - next_bev.detach()).abs().mean(dim=(1, 2, 3))  # (B,)
        mask = torch.ones_like(err) if next_valid is None else next_valid.to(err.dtype)
        future = lc.future_weight * (err * mask).sum() / mask.sum().clamp(min=1)
    return Losses(total=plan + prior + depth + future, plan=plan, plan_prior=prior, depth=depth, future=future)
