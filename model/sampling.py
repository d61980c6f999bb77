"""Bilinear sampling behind two small functions, so that export can swap them.

Every sampling in the network goes through :func:`bilinear_sample` (the view
transform, the BEV warp) or :func:`deform_attention_core` (FGTR). Both are
``grid_sample`` with bilinear weights, zero padding and ``align_corners=False``, as
in the released code. The exporter replaces the module attributes
(``export/patches.py``) for its custom-op and Gather-only variants; the model
always calls them through this module, never by a local alias.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bilinear_sample(value: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Sample ``value`` (M, C, H, W) at ``grid`` (M, Ho, Wo, 2) in [-1, 1] -> (M, C, Ho, Wo).

    grid[..., 0] indexes W (columns), grid[..., 1] indexes H (rows); outside is 0.
    """
    return F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def deform_attention_core(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Single-level multi-scale deformable attention core (mmcv MSDA, one level).

    Args:
        value: (B, heads, dh, H, W) per-head value maps.
        locations: (B, Q, heads, P, 2) sampling locations in [0, 1] (x = column, y = row).
        weights: (B, Q, heads, P) attention weights (already softmaxed over P).

    Returns:
        (B, Q, heads * dh): per head the weighted sum of the bilinear samples.
    """
    b, heads, dh, h, w = value.shape
    q, p = locations.shape[1], locations.shape[3]
    grid = (2.0 * locations - 1.0).permute(0, 2, 1, 3, 4).reshape(b * heads, q, p, 2)
    sampled = bilinear_sample(value.reshape(b * heads, dh, h, w), grid)  # (B*heads, dh, Q, P)
    attn = weights.permute(0, 2, 1, 3).reshape(b * heads, 1, q, p)
    out = (sampled * attn).sum(-1)  # (B*heads, dh, Q)
    return out.reshape(b, heads * dh, q).transpose(1, 2)
