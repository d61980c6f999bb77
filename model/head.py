"""ResWorld planning head: TR-World + FGTR on the k + 1 aligned BEV embeddings.

Steps H1-H20 of the reference (section 4.6) with the paper's equation numbers.
Released module names (``pts_bbox_head.*``) so that checkpoints load key for key.
Paper-vs-code differences are the :class:`model.config.Flags`.

Tensors: B batch, T frames [t, t-1, ..., t-k], E embed dims, L = rows * cols BEV
cells, N_s scene tokens, Q = modes * steps waypoint queries. Sequence-first (L, B, C)
inside the transformer layers, as in mmcv.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from model import sampling
from model.blocks import (
    MLN,
    ConvModule,
    Decoder,
    DeformableAttention,
    LearnedPositionalEncoding,
    Mlp,
    SELayerMLP,
    TokenFuser,
    TokenLearner,
)
from model.config import ResWorldConfig


class HeadOutputs(NamedTuple):
    prior_trajectory: torch.Tensor  # (B, modes, steps, 2) per-step offsets, planning frame, m
    final_trajectory: torch.Tensor  # (B, modes, steps, 2)
    bev_future: torch.Tensor  # (B, E, rows, cols) B_future (B_fuse when TR-World is off)


def trajectory_decoder(dims: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dims, dims), nn.ReLU(), nn.Linear(dims, dims), nn.ReLU(), nn.Linear(dims, 2))


def warp_bev(cfg: ResWorldConfig, bev: torch.Tensor, frame_to_current: torch.Tensor) -> torch.Tensor:
    """Warp BEV maps built in their own ego frame into the current ego frame.

    bev (M, E, rows, cols), frame_to_current (M, 4, 4) (frame ego -> current ego).
    Each current cell centre p is looked up at ``R^T (p - t)`` in the frame's map
    (the planar part of the rigid transform), bilinear, zeros outside.
    """
    m, _, rows, cols = bev.shape
    (x0, x1), (y0, y1) = cfg.bev.x_range, cfg.bev.y_range
    xs = x0 + (torch.arange(cols, dtype=bev.dtype, device=bev.device) + 0.5) * ((x1 - x0) / cols)
    ys = y0 + (torch.arange(rows, dtype=bev.dtype, device=bev.device) + 0.5) * ((y1 - y0) / rows)
    pts = torch.stack([xs[None, :].expand(rows, cols), ys[:, None].expand(rows, cols)], -1).reshape(1, -1, 2)
    rot = frame_to_current[:, :2, :2]
    trans = frame_to_current[:, :2, 3]
    src = (pts - trans[:, None, :]) @ rot  # (M, L, 2) = R^T (p - t)
    gx = (src[..., 0] - x0) / (x1 - x0) * 2.0 - 1.0
    gy = (src[..., 1] - y0) / (y1 - y0) * 2.0 - 1.0
    grid = torch.stack([gx, gy], -1).reshape(m, rows, cols, 2)
    return sampling.bilinear_sample(bev, grid)


class ResWorldHead(nn.Module):
    """Planning head (released ``ResWorldHead``).

    Args:
        cfg: network config (``cfg.head``, ``cfg.bev``, ``cfg.flags``).
    """

    def __init__(self, cfg: ResWorldConfig):
        super().__init__()
        hc, e = cfg.head, cfg.bev.embed_dims
        rows, cols = cfg.bev.head_size
        self.cfg = cfg
        self.rows, self.cols = rows, cols
        self.num_queries = hc.num_modes * hc.fut_steps
        self.ego_fut_decoder = trajectory_decoder(e)
        self.init_ego_fut_decoder = trajectory_decoder(e)
        self.navi_embedding = nn.Embedding(hc.num_modes, e)
        self.navi_se = SELayerMLP(e)
        self.canbus_mlp = Mlp(hc.can_bus_dims, e, e)
        self.canbus_se = SELayerMLP(e)
        self.bev_fusion_conv = ConvModule(cfg.num_frames * e, e, 3, padding=1, relu=True)
        self.way_point = nn.Embedding(self.num_queries, 2 * e)
        self.tokenlearner = TokenLearner(2 * e, hc.tokenlearner_hidden, hc.num_tokens)
        self.res_tokenlearner = TokenLearner(2 * e, hc.tokenlearner_hidden, hc.num_tokens)
        self.tokenfuser = TokenFuser(e, hc.num_tokens, hc.fuser_hidden)
        self.latent_decoder = Decoder(hc.latent_layers, e, hc.num_heads, hc.ffn_dims)
        self.way_decoder = Decoder(hc.way_layers, e, hc.num_heads, hc.ffn_dims)
        self.res_latent_decoder = Decoder(hc.res_layers, e, hc.num_heads, hc.ffn_dims)
        self.col_attn = DeformableAttention(e, hc.num_heads, hc.num_points, rows, cols)
        self.action_mln = MLN(e, 2 * hc.fut_steps)
        self.positional_encoding = LearnedPositionalEncoding(e // 2, rows, cols)
        if cfg.flags.ego_status:
            self.ego_status_mlp = Mlp(hc.can_bus_dims, e, e)
        if cfg.flags.residual_refinement:
            # the correction starts at zero, so training starts from final = prior; the
            # earlier layers draw the same random numbers as without the flag
            nn.init.zeros_(self.ego_fut_decoder[-1].weight)
            nn.init.zeros_(self.ego_fut_decoder[-1].bias)

    def reference_points(self, waypoints: torch.Tensor) -> torch.Tensor:
        """Absolute planning-frame waypoints (B, Q, 2) -> normalised BEV (column, row) in [0, 1].

        ``official`` (H14, reference 6.1): x_plan indexes columns over the y range and
        y_plan the rows over the x range (transposed, kept to match the checkpoint).
        ``geometric``: column from ego x = y_plan, row from ego y = -x_plan.
        """
        (x0, x1), (y0, y1) = self.cfg.bev.x_range, self.cfg.bev.y_range
        px, py = waypoints[..., 0], waypoints[..., 1]
        if self.cfg.flags.ref_points == "official":
            return torch.stack([(px - y0) / (y1 - y0), (py - x0) / (x1 - x0)], -1)
        return torch.stack([(py - x0) / (x1 - x0), (-px - y0) / (y1 - y0)], -1)

    def forward(
        self,
        bev: torch.Tensor,  # (B, T, E, rows, cols), frames [t, t-1, ...]
        can_bus: torch.Tensor,  # (B, T, 18)
        command: torch.Tensor,  # (B,) int64: 0 right, 1 left, 2 straight
        frame_to_current: torch.Tensor | None = None,  # (B, T, 4, 4), warp mode
    ) -> HeadOutputs:
        cfg, hc = self.cfg, self.cfg.head
        b, t, e, rows, cols = bev.shape
        length = rows * cols

        if cfg.flags.temporal_mode == "warp":
            assert frame_to_current is not None, "warp mode needs frame_to_current"
            history = warp_bev(cfg, bev[:, 1:].reshape(b * (t - 1), e, rows, cols), frame_to_current[:, 1:].reshape(-1, 4, 4))
            bev = torch.cat([bev[:, :1], history.reshape(b, t - 1, e, rows, cols)], dim=1)

        # H1-H3: CAN-bus embedding gates each frame's BEV
        can_emb = self.canbus_mlp(can_bus)[:, :, None, :]  # (B, T, 1, E)
        frames = bev.flatten(3).transpose(2, 3)  # (B, T, L, E)
        frames = self.canbus_se(frames, can_emb)  # E_single

        # (1) B_fuse = Conv(Concat(B_t, ..., B_{t-k})), channel = f * E + c
        fused = self.bev_fusion_conv(frames.transpose(2, 3).reshape(b, t * e, rows, cols))
        fused = fused.flatten(2).transpose(1, 2)  # (B, L, E)

        # H5-H7: positional encoding, command gate
        pos = self.positional_encoding()[None].expand(b, -1, -1)  # (B, L, E)
        cmd_emb = self.navi_embedding.weight[command][:, None, :]  # (B, 1, E)
        gated = self.navi_se(fused, cmd_emb)  # G
        q_map = torch.cat([gated, pos], dim=-1)  # (B, L, 2E)

        # (2) S_fuse = AvgPool(SA(B_fuse) * B_fuse); (3) self-attention over the tokens
        scene, _ = self.tokenlearner(q_map)  # (B, N_s, 2E)
        scene = scene.transpose(0, 1)  # (N_s, B, 2E)
        tokens, tokens_pos = scene[..., :e], scene[..., e:]
        tokens = self.latent_decoder(tokens, query_pos=tokens_pos)

        # (4) T_prior = MLP(CrossAttention(W, S_fuse, S_fuse))
        way = self.way_point.weight
        way_pos = way[:, None, :e].expand(-1, b, -1)  # positional half first here (H11)
        way_q = way[:, None, e:].expand(-1, b, -1)
        if cfg.flags.ego_status:  # "+ ego status": current CAN-bus vector joins every query
            way_q = way_q + self.ego_status_mlp(can_bus[:, 0])[None]
        queries = self.way_decoder(way_q, query_pos=way_pos, memory=tokens, key_pos=tokens_pos)  # (Q, B, E)
        prior = self.init_ego_fut_decoder(queries).transpose(0, 1).reshape(b, hc.num_modes, hc.fut_steps, 2)

        # TR-World: (5) S_i = AvgPool(SA(B_fuse) * B_i); R_i = S_i - S_{i-1}; (6) R^ = sum SelfAttention(R_i)
        if cfg.flags.use_tr_world:
            attn = self.res_tokenlearner.attention(q_map)  # (B, N_s, L), one map for every frame
            # positional halves cancel in S_i - S_{i-1}, so only content is pooled
            num_res = 1 if cfg.flags.residuals == "official" else t - 1
            action = prior[torch.arange(b, device=prior.device), command].reshape(b, 2 * hc.fut_steps)
            world = None
            for i in range(num_res):
                residual = attn @ (frames[:, i] - frames[:, i + 1])  # (B, N_s, E)
                r = self.action_mln(residual.transpose(0, 1), action)
                r = self.res_latent_decoder(r)  # positional embedding is exactly zero
                world = r if world is None else world + r
            # (7) B_future = MLP(B_fuse) (x) R^ + B_fuse
            future = self.tokenfuser(world.transpose(0, 1), gated) + gated  # (B, L, E)
        else:
            future = gated

        # (8) W = DeformAttention(W, B_future, T_prior); (9) T_final = MLP(W)
        if cfg.flags.use_fgtr or cfg.flags.use_tr_world:
            waypoints = prior.cumsum(dim=2).reshape(b, self.num_queries, 2)
            if not cfg.flags.use_fgtr:
                # ablation "+TR-World" alone: B_future is still read, but around the ego
                # instead of the prior waypoints (no trajectory guidance)
                waypoints = torch.zeros_like(waypoints)
            reference = self.reference_points(waypoints)
            refined = self.col_attn(queries, future, reference)
            final = self.ego_fut_decoder(refined).transpose(0, 1).reshape(b, hc.num_modes, hc.fut_steps, 2)
            if cfg.flags.residual_refinement:  # experiment: (9) as a correction, T_final = T_prior + MLP(W)
                final = prior + final
        else:  # baseline (SSR-like): the prior is the plan
            final = prior

        bev_future = future.transpose(1, 2).reshape(b, e, rows, cols)
        return HeadOutputs(prior_trajectory=prior, final_trajectory=final, bev_future=bev_future)
