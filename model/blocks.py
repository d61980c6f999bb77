"""Small shared blocks of the stages, named as in the released code.

Reference section 4.5 defines each primitive; parameter names follow section 2.7
(``fc1``/``fc2``, ``mlp_reduce``/``mlp_expand``, mmcv transformer-layer keys
``attentions.0.attn``, ``ffns.0.layers``, ``norms``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model import sampling


class Mlp(nn.Module):
    """fc1 -> ReLU (or GELU) -> fc2; the released dropouts are 0 and omitted."""

    def __init__(self, cin: int, hidden: int, cout: int, gelu: bool = False):
        super().__init__()
        self.fc1 = nn.Linear(cin, hidden)
        self.fc2 = nn.Linear(hidden, cout)
        self.gelu = gelu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.fc1(x)
        x = F.gelu(x) if self.gelu else F.relu(x)
        return self.fc2(x)


class ConvModule(nn.Module):
    """mmcv ConvModule without norm: ``<p>.conv`` (2-D, with bias), optional ReLU.

    Used by the image neck (``img_neck.*_convs``) and the head's ``bev_fusion_conv``.
    """

    def __init__(self, cin: int, cout: int, kernel: int, padding: int = 0, relu: bool = False):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, padding=padding, bias=True)
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        return F.relu(x) if self.relu else x


class SELayerMLP(nn.Module):
    """``x * sigmoid(W_e relu(W_r s + b_r) + b_e)``; the gate depends only on ``s``."""

    def __init__(self, channels: int):
        super().__init__()
        self.mlp_reduce = nn.Linear(channels, channels)
        self.mlp_expand = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(self.mlp_expand(F.relu(self.mlp_reduce(s))))


def group_norm_tokens(norm: nn.GroupNorm, x: torch.Tensor) -> torch.Tensor:
    """GroupNorm(1, C) over a (B, L, C) token map: normalises all L x C values jointly."""
    return norm(x.transpose(1, 2)).transpose(1, 2)


class TokenLearner(nn.Module):
    """Pool N_s tokens with N_s spatial attention maps (paper eq. 2 and 5).

    ``S = softmax_L(MLP(GN(X)))^T`` (B, N_s, L); ``tokens = S @ X`` (B, N_s, C): the
    attention-weighted spatial mean of the *un-normalised* input.
    """

    def __init__(self, channels: int, hidden: int, num_tokens: int):
        super().__init__()
        self.layer_norm = nn.GroupNorm(1, channels, eps=1e-6)  # released name, GroupNorm(1, C)
        self.mlp = Mlp(channels, hidden, num_tokens, gelu=True)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, L, C) -> attention maps (B, N_s, L), each summing to 1 over L."""
        logits = self.mlp(group_norm_tokens(self.layer_norm, x))  # (B, L, N_s)
        return logits.transpose(1, 2).softmax(dim=-1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        attn = self.attention(x)
        return attn @ x, attn  # (B, N_s, C), (B, N_s, L)


class TokenFuser(nn.Module):
    """Paint tokens back onto a dense map (paper eq. 7, released TokenFuser).

    ``out[b, l, c] = sum_s GN2(dense(GN1(T)))[b, c, s] * sigmoid(MLP(GN(F)))[b, l, s]``;
    the caller adds ``F`` (the residual ``+ B_fuse``).
    """

    def __init__(self, channels: int, num_tokens: int, hidden: int):
        super().__init__()
        self.norm = nn.GroupNorm(1, channels, eps=1e-6)
        self.norm1 = nn.GroupNorm(1, channels, eps=1e-6)
        self.norm2 = nn.GroupNorm(1, channels, eps=1e-6)
        self.dense = nn.Linear(num_tokens, hidden)
        self.mlp = Mlp(channels, hidden, hidden, gelu=True)

    def forward(self, tokens: torch.Tensor, dense_map: torch.Tensor) -> torch.Tensor:
        """tokens (B, N_s, C), dense_map (B, L, C) -> (B, L, C)."""
        t = self.norm1(tokens.transpose(1, 2))  # (B, C, N_s)
        t = self.norm2(self.dense(t))  # (B, C, hidden)
        mix = torch.sigmoid(self.mlp(group_norm_tokens(self.norm, dense_map)))  # (B, L, hidden)
        return torch.einsum("bcs,bls->blc", t, mix)


class MLN(nn.Module):
    """Motion-aware layer norm: ``gamma(c) * LN(x) + beta(c)``, ``c = relu(W a + b)``."""

    def __init__(self, channels: int, cond_dims: int):
        super().__init__()
        self.reduce = nn.Sequential(nn.Linear(cond_dims, channels), nn.ReLU())
        self.gamma = nn.Linear(channels, channels)
        self.beta = nn.Linear(channels, channels)
        self.ln = nn.LayerNorm(channels, elementwise_affine=False)
        nn.init.zeros_(self.gamma.weight)
        nn.init.ones_(self.gamma.bias)
        nn.init.zeros_(self.beta.weight)
        nn.init.zeros_(self.beta.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (L, B, C), cond (B, cond_dims) -> (L, B, C)."""
        c = self.reduce(cond)[None]  # (1, B, C)
        return self.gamma(c) * self.ln(x) + self.beta(c)


class LearnedPositionalEncoding(nn.Module):
    """mmdet LearnedPositionalEncoding: [col_embed[w], row_embed[h]] per cell."""

    def __init__(self, half_dims: int, rows: int, cols: int):
        super().__init__()
        self.row_embed = nn.Embedding(rows, half_dims)
        self.col_embed = nn.Embedding(cols, half_dims)

    def forward(self) -> torch.Tensor:
        """-> (rows * cols, 2 * half_dims), token n = row * cols + col."""
        rows, cols = self.row_embed.num_embeddings, self.col_embed.num_embeddings
        col = self.col_embed.weight[None, :, :].expand(rows, cols, -1)
        row = self.row_embed.weight[:, None, :].expand(rows, cols, -1)
        return torch.cat([col, row], dim=-1).reshape(rows * cols, -1)


class _Attention(nn.Module):
    """Holds ``attn`` (torch MultiheadAttention, packed in_proj) like mmcv's wrapper."""

    def __init__(self, dims: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dims, heads, dropout=0.0)


class _FFN(nn.Module):
    def __init__(self, dims: int, hidden: int):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(dims, hidden), nn.ReLU(inplace=True), nn.Dropout(0.0)),
            nn.Linear(hidden, dims),
            nn.Dropout(0.0),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class TransformerLayer(nn.Module):
    """Post-norm mmcv BaseTransformerLayer: (self or cross) attn, norm, ffn, norm.

    Self-attention uses the query as key and value; cross-attention uses ``memory``.
    Sequence-first tensors (L, B, C).
    """

    def __init__(self, dims: int, heads: int, ffn_dims: int):
        super().__init__()
        self.attentions = nn.ModuleList([_Attention(dims, heads)])
        self.ffns = nn.ModuleList([_FFN(dims, ffn_dims)])
        self.norms = nn.ModuleList([nn.LayerNorm(dims), nn.LayerNorm(dims)])

    def forward(
        self,
        x: torch.Tensor,
        query_pos: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
        key_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        q = x if query_pos is None else x + query_pos
        if memory is None:  # self-attention: key = value = query tensor, key_pos = query_pos
            k, v = q, x
        else:
            k = memory if key_pos is None else memory + key_pos
            v = memory
        attn, _ = self.attentions[0].attn(q, k, v, need_weights=False)
        y = self.norms[0](x + attn)
        return self.norms[1](y + self.ffns[0](y))


class Decoder(nn.Module):
    """A stack of :class:`TransformerLayer` under the released name ``layers``."""

    def __init__(self, num_layers: int, dims: int, heads: int, ffn_dims: int):
        super().__init__()
        self.layers = nn.ModuleList(TransformerLayer(dims, heads, ffn_dims) for _ in range(num_layers))

    def forward(self, x, query_pos=None, memory=None, key_pos=None) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, query_pos=query_pos, memory=memory, key_pos=key_pos)
        return x


class DeformableAttention(nn.Module):
    """Single-level mmcv MultiScaleDeformableAttention (FGTR, paper eq. 8).

    Offsets are normalised by the map's (cols, rows); the sampling core is
    :func:`model.sampling.deform_attention_core`.
    """

    def __init__(self, dims: int, heads: int, points: int, rows: int, cols: int):
        super().__init__()
        self.heads, self.points = heads, points
        self.rows, self.cols = rows, cols
        # offsets are in cells; locations in [0, 1] of (columns, rows)
        self.register_buffer("offset_norm", torch.tensor([float(cols), float(rows)]), persistent=False)
        self.sampling_offsets = nn.Linear(dims, heads * points * 2)
        self.attention_weights = nn.Linear(dims, heads * points)
        self.value_proj = nn.Linear(dims, dims)
        self.output_proj = nn.Linear(dims, dims)
        self.dropout = nn.Dropout(0.1)
        self._init_weights()

    def _init_weights(self) -> None:
        # mmcv's init: zero offsets weights, bias fans points out along head directions
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.heads, dtype=torch.float32) * (2.0 * torch.pi / self.heads)
        grid = torch.stack([angles.cos(), angles.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True)[0]
        grid = grid.view(self.heads, 1, 2).repeat(1, self.points, 1)
        grid = grid * torch.arange(1, self.points + 1, dtype=torch.float32).view(1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def sampling(self, query: torch.Tensor, reference: torch.Tensor):
        """Sampling locations (B, Q, heads, P, 2) and weights (B, Q, heads, P)."""
        b, q, _ = query.shape
        offsets = self.sampling_offsets(query).view(b, q, self.heads, self.points, 2)
        weights = self.attention_weights(query).view(b, q, self.heads, self.points).softmax(-1)
        locations = reference[:, :, None, None, :] + offsets / self.offset_norm
        return locations, weights

    def forward(self, query: torch.Tensor, value: torch.Tensor, reference: torch.Tensor):
        """query (Q, B, C), value (B, rows*cols, C), reference (B, Q, 2) in [0, 1] -> (Q, B, C)."""
        rows, cols = self.rows, self.cols
        identity = query
        q = query.transpose(0, 1)  # (B, Q, C)
        b, length, c = value.shape
        v = self.value_proj(value).view(b, length, self.heads, c // self.heads)
        v = v.permute(0, 2, 3, 1).reshape(b, self.heads, c // self.heads, rows, cols)
        locations, weights = self.sampling(q, reference)
        out = self.output_proj(sampling.deform_attention_core(v, locations, weights))  # (B, Q, C)
        return self.dropout(out).transpose(0, 1) + identity
