"""The head's equations checked against hand computations on small tensors."""

from __future__ import annotations

import numpy as np
import torch

from model import sampling
from model.blocks import TokenFuser, TokenLearner
from model.config import get_config
from model.head import warp_bev
from model.network import ResWorld
from tests.model.test_network import to_torch
from tests.conftest import make_inputs


def test_tokenlearner_is_attention_weighted_spatial_mean():
    torch.manual_seed(0)
    tl = TokenLearner(channels=8, hidden=6, num_tokens=3)
    x = torch.randn(2, 20, 8)
    tokens, attn = tl(x)
    assert torch.allclose(attn.sum(-1), torch.ones(2, 3), atol=1e-6)
    assert (attn > 0).all()
    manual = torch.einsum("bsl,blc->bsc", attn, x)  # un-normalised input is pooled
    assert torch.allclose(tokens, manual, atol=1e-6)


def test_tokenfuser_matches_its_formula():
    torch.manual_seed(0)
    fuser = TokenFuser(channels=4, num_tokens=3, hidden=5)
    for p in fuser.parameters():
        torch.nn.init.normal_(p)
    tokens, dense = torch.randn(2, 3, 4), torch.randn(2, 7, 4)

    def gn(x, norm):  # GroupNorm(1, C) over (B, C, ...) by hand
        mu = x.mean(dim=tuple(range(1, x.dim())), keepdim=True)
        var = x.var(dim=tuple(range(1, x.dim())), unbiased=False, keepdim=True)
        shape = (1, -1) + (1,) * (x.dim() - 2)
        return (x - mu) / torch.sqrt(var + 1e-6) * norm.weight.view(shape) + norm.bias.view(shape)

    t = gn(tokens.transpose(1, 2), fuser.norm1)  # (B, C, N_s)
    t = gn(torch.einsum("bcs,hs->bch", t, fuser.dense.weight) + fuser.dense.bias, fuser.norm2)
    f = gn(dense.transpose(1, 2), fuser.norm).transpose(1, 2)
    hidden = torch.nn.functional.gelu(f @ fuser.mlp.fc1.weight.T + fuser.mlp.fc1.bias)
    mix = torch.sigmoid(hidden @ fuser.mlp.fc2.weight.T + fuser.mlp.fc2.bias)  # (B, L, hidden)
    manual = torch.einsum("bch,blh->blc", t, mix)
    assert torch.allclose(fuser(tokens, dense), manual, atol=1e-5)


def _captures(model):
    """Hooks recording E_single, the residual attention maps and the world-model inputs."""
    head = model.pts_bbox_head
    seen = {"frames": [], "attn": [], "mln_in": []}
    head.canbus_se.register_forward_hook(lambda m, i, o: seen["frames"].append(o))
    head.action_mln.register_forward_hook(lambda m, i, o: seen["mln_in"].append(i[0]))
    original = head.res_tokenlearner.attention

    def attention(x):
        out = original(x)
        seen["attn"].append(out)
        return out

    head.res_tokenlearner.attention = attention
    return seen


def test_residuals_use_one_attention_map_for_all_frames():
    for residuals, expected in (("official", 1), ("paper", 2)):
        torch.manual_seed(0)
        cfg = get_config("tiny").replace(flags__residuals=residuals)
        model = ResWorld(cfg).eval()
        seen = _captures(model)
        with torch.no_grad():
            model(**to_torch(make_inputs(cfg, seed=5)))
        assert len(seen["attn"]) == 1, "one spatial attention map (from B_fuse) per forward"
        attn, frames = seen["attn"][0], seen["frames"][0]  # (B, N_s, L), (B, T, L, E)
        assert len(seen["mln_in"]) == expected
        for i, got in enumerate(seen["mln_in"]):
            manual = (attn @ frames[:, i] - attn @ frames[:, i + 1]).transpose(0, 1)  # S_i - S_{i-1}
            assert torch.allclose(got, manual, atol=1e-4)


def bilinear_by_hand(value: np.ndarray, x: float, y: float) -> np.ndarray:
    """value (C, H, W); (x, y) normalised in [0, 1]; align_corners=False, zeros outside."""
    c, h, w = value.shape
    px, py = x * w - 0.5, y * h - 0.5
    x0, y0 = int(np.floor(px)), int(np.floor(py))
    out = np.zeros(c)
    for yy, wy in ((y0, 1 - (py - y0)), (y0 + 1, py - y0)):
        for xx, wx in ((x0, 1 - (px - x0)), (x0 + 1, px - x0)):
            if 0 <= yy < h and 0 <= xx < w:
                out += wx * wy * value[:, yy, xx]
    return out


def test_fgtr_with_zero_offsets_samples_at_the_prior_waypoints():
    torch.manual_seed(0)
    cfg = get_config("tiny")
    model = ResWorld(cfg).eval()
    head = model.pts_bbox_head
    torch.nn.init.zeros_(head.col_attn.sampling_offsets.weight)
    torch.nn.init.zeros_(head.col_attn.sampling_offsets.bias)
    seen = {}
    original = sampling.deform_attention_core

    def spy(value, locations, weights):
        seen.update(value=value, locations=locations, weights=weights)
        return original(value, locations, weights)

    sampling.deform_attention_core = spy
    try:
        with torch.no_grad():
            out = model(**to_torch(make_inputs(cfg, seed=6)))
    finally:
        sampling.deform_attention_core = original
    waypoints = out.prior_trajectory.cumsum(2).reshape(1, -1, 2)
    reference = head.reference_points(waypoints)  # (1, Q, 2)
    loc = seen["locations"]  # (1, Q, heads, P, 2)
    assert torch.allclose(loc, reference[:, :, None, None, :].expand_as(loc), atol=1e-6)
    # geometric flag: a waypoint (x right, y forward) lands on ego (x = y_plan, y = -x_plan)
    (x0, x1), (y0, y1) = cfg.bev.x_range, cfg.bev.y_range
    ref = reference[0, 0].numpy()
    wp = waypoints[0, 0].numpy()
    assert np.allclose(ref, [(wp[1] - x0) / (x1 - x0), (-wp[0] - y0) / (y1 - y0)], atol=1e-6)
    # the core's output for head 0 is the weighted bilinear sample at the reference
    value, weights = seen["value"][0, 0].numpy(), seen["weights"][0, 0, 0].numpy()
    core = original(seen["value"], loc, seen["weights"])[0, 0, : value.shape[0]].numpy()
    manual = sum(weights[p] * bilinear_by_hand(value, *loc[0, 0, 0, p].numpy()) for p in range(len(weights)))
    assert np.allclose(core, manual, atol=1e-5)


def test_official_reference_points_are_transposed():
    cfg = get_config("official")
    head = ResWorld(cfg.replace(head__latent_layers=1)).pts_bbox_head
    ref = head.reference_points(torch.tensor([[[0.0, 10.0]]]))  # 10 m straight ahead
    assert torch.allclose(ref, torch.tensor([[[0.5, 40.0 / 60.0]]]))  # (X+15)/30, (Y+30)/60


def test_warp_shifts_by_whole_cells():
    cfg = get_config("tiny")
    rows, cols = cfg.bev.head_size
    cell_x = (cfg.bev.x_range[1] - cfg.bev.x_range[0]) / cols
    cell_y = (cfg.bev.y_range[1] - cfg.bev.y_range[0]) / rows
    bev = torch.randn(1, 4, rows, cols)
    move = torch.eye(4)[None]
    move[0, 0, 3] = -2 * cell_x  # the frame's ego sat 2 cells behind the current one
    move[0, 1, 3] = 1 * cell_y  # and 1 cell to the left
    warped = warp_bev(cfg, bev, move)
    # a static point at frame cell (r, c) is at current cell (r + 1, c - 2)
    assert torch.allclose(warped[..., 1:, : cols - 2], bev[..., : rows - 1, 2:], atol=1e-5)
    assert torch.all(warped[..., 0, :] == 0) and torch.all(warped[..., :, cols - 2 :] == 0)
    assert torch.allclose(warp_bev(cfg, bev, torch.eye(4)[None]), bev, atol=1e-5)
