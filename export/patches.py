"""Export-only substitutions of the network's sampling functions.

The model calls :func:`model.sampling.bilinear_sample` (view transform, BEV warp)
and :func:`model.sampling.deform_attention_core` (FGTR) through the module
attribute; :func:`deform_op_patch` swaps those attributes for the length of an
export and restores them afterwards. Nothing in ``model/`` knows it is exported.

``gridsample``  no patch: ``F.grid_sample`` exports as ONNX GridSample (opset >= 16).
``custom``      the deformable attention core becomes one ``ai.onnx.contrib``
                ``ResWorldDeformAttn`` node (torch custom op ``resworld::deform_attn``
                with an ONNX translation); its kernel is ``resworld_runtime/custom_ops.py``.
                The view transform and warp keep GridSample.
``decomposed``  both functions sample with Gather and arithmetic only (no GridSample),
                for opsets < 16 and runtimes without GridSample.

All three compute bilinear sampling with zero padding and ``align_corners=False``.

:func:`precise_group_norm` (every export): ``nn.GroupNorm`` as a two-stage mean and
two-pass variance instead of ONNX InstanceNormalization, whose onnxruntime CPU
kernel accumulates over the whole group in one float32 pass and loses ~1e-4
(relative) on the head's GroupNorm(1, C) over 256 x 10 000 values (official
config); that alone moved the official final trajectory by 4e-5 m.
:func:`export_patches` applies both.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

from resworld_runtime.custom_ops import DEFORM_ATTN_OP, DOMAIN
from model import sampling

DEFORM_OPS = ("gridsample", "custom", "decomposed")
MIN_OPSET = {"gridsample": 16, "custom": 16, "decomposed": 14}  # GridSample-16; attention (SDPA) needs 14


# ---------------------------------------------------------------- decomposed (Gather only)


def gather_bilinear_sample(value: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """:func:`model.sampling.bilinear_sample` from Floor, Gather and arithmetic.

    value (M, C, H, W), grid (M, Ho, Wo, 2) in [-1, 1] -> (M, C, Ho, Wo); zero padding,
    ``align_corners=False`` (pixel centres at (i + 0.5) / size * 2 - 1).
    """
    m, c, h, w = value.shape
    ho, wo = grid.shape[1], grid.shape[2]
    # unnormalise as grid_sample does, then clamp far-away points (behind-camera
    # projections reach 1e7) to one pixel outside so that the integer casts stay small;
    # a point clamped to -1 or size still gets weight 0 from every in-bounds corner.
    x = (((grid[..., 0] + 1.0) * w - 1.0) * 0.5).clamp(-1.0, float(w))  # (M, Ho, Wo)
    y = (((grid[..., 1] + 1.0) * h - 1.0) * 0.5).clamp(-1.0, float(h))
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    flat = value.permute(0, 2, 3, 1).reshape(m * h * w, c)  # one row of C channels per pixel
    base = (torch.arange(m, device=value.device) * (h * w)).view(m, 1, 1)
    out = None
    for dy, wy in ((0.0, 1.0 - fy), (1.0, fy)):
        for dx, wx in ((0.0, 1.0 - fx), (1.0, fx)):
            xi, yi = x0 + dx, y0 + dy
            valid = (xi >= 0.0) & (xi <= w - 1.0) & (yi >= 0.0) & (yi <= h - 1.0)
            index = base + yi.clamp(0.0, h - 1.0).long() * w + xi.clamp(0.0, w - 1.0).long()  # (M, Ho, Wo)
            weight = (wx * wy * valid.to(value.dtype))[..., None]  # (M, Ho, Wo, 1)
            term = flat[index.reshape(-1)].reshape(m, ho, wo, c) * weight
            out = term if out is None else out + term
    return out.permute(0, 3, 1, 2)


def gather_deform_attention_core(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """:func:`model.sampling.deform_attention_core` over :func:`gather_bilinear_sample`."""
    b, heads, dh, h, w = value.shape
    q, p = locations.shape[1], locations.shape[3]
    grid = (2.0 * locations - 1.0).permute(0, 2, 1, 3, 4).reshape(b * heads, q, p, 2)
    sampled = gather_bilinear_sample(value.reshape(b * heads, dh, h, w), grid)  # (B*heads, dh, Q, P)
    attn = weights.permute(0, 2, 1, 3).reshape(b * heads, 1, q, p)
    out = (sampled * attn).sum(-1)
    return out.reshape(b, heads * dh, q).transpose(1, 2)


# ---------------------------------------------------------------- custom (one node)


@torch.library.custom_op("resworld::deform_attn", mutates_args=())
def deform_attn(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Torch side of the ``ResWorldDeformAttn`` node: the model's core math, eagerly.

    Spelled out with ``F.grid_sample`` rather than calling ``sampling.deform_attention_core``,
    which is this op while the patch is active.
    """
    b, heads, dh, h, w = value.shape
    q, p = locations.shape[1], locations.shape[3]
    grid = (2.0 * locations - 1.0).permute(0, 2, 1, 3, 4).reshape(b * heads, q, p, 2)
    sampled = F.grid_sample(value.reshape(b * heads, dh, h, w), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    attn = weights.permute(0, 2, 1, 3).reshape(b * heads, 1, q, p)
    return (sampled * attn).sum(-1).reshape(b, heads * dh, q).transpose(1, 2).contiguous()


@deform_attn.register_fake
def _deform_attn_fake(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    b, heads, dh = value.shape[:3]
    return value.new_empty((b, locations.shape[1], heads * dh))


def custom_deform_attention_core(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    return torch.ops.resworld.deform_attn(value, locations, weights)


def register_onnx_schema() -> None:
    """Declare the node's signature to ``onnx.defs`` (export process only).

    The dynamo exporter's onnxscript builder and ``onnx.checker`` both look nodes up
    by schema; the runtime needs none (onnxruntime-extensions provides the kernel).
    """
    import onnx

    if onnx.defs.has(DEFORM_ATTN_OP, DOMAIN):
        return
    param = onnx.defs.OpSchema.FormalParameter
    schema = onnx.defs.OpSchema(
        DEFORM_ATTN_OP,
        DOMAIN,
        1,
        doc="ResWorld FGTR deformable attention core (resworld_runtime/custom_ops.py): bilinear, zero padding, align_corners=False.",
        inputs=[
            param("value", "T", "(B, heads, dh, H, W) per-head value maps"),
            param("locations", "T", "(B, Q, heads, P, 2) sampling locations in [0, 1], x = column"),
            param("weights", "T", "(B, Q, heads, P) attention weights"),
        ],
        outputs=[param("output", "T", "(B, Q, heads * dh)")],
        type_constraints=[("T", ["tensor(float)"], "float32 only")],
    )
    onnx.defs.register_schema(schema)


def onnx_translation_table() -> dict:
    """dynamo exporter: ``resworld::deform_attn`` -> one ``ai.onnx.contrib`` node (onnxscript)."""
    import onnxscript

    register_onnx_schema()
    contrib = onnxscript.values.Opset(DOMAIN, 1)

    def deform_attn_onnx(value, locations, weights):
        return getattr(contrib, DEFORM_ATTN_OP)(value, locations, weights)

    return {torch.ops.resworld.deform_attn.default: deform_attn_onnx}


_SYMBOLIC_REGISTERED: set[int] = set()


def register_torchscript_symbolic(opset: int) -> None:
    """TorchScript exporter: the same node through a symbolic function."""
    if opset in _SYMBOLIC_REGISTERED:
        return

    def symbolic(g, value, locations, weights):
        # state the rank: with no type the tracer's batch-2 shapes leaked into later value_info
        # and onnxruntime's Gemm fusion trusted them (a wrong Reshape at batch 1)
        out = g.op(f"{DOMAIN}::{DEFORM_ATTN_OP}", value, locations, weights)
        return out.setType(value.type().with_dtype(torch.float32).with_sizes([None, None, None]))

    torch.onnx.register_custom_op_symbolic("resworld::deform_attn", symbolic, opset)
    _SYMBOLIC_REGISTERED.add(opset)


# ---------------------------------------------------------------- the patch


@contextlib.contextmanager
def deform_op_patch(deform_op: str) -> Iterator[None]:
    """Swap the sampling functions for ``deform_op`` while exporting; always restores them."""
    if deform_op not in DEFORM_OPS:
        raise ValueError(f"deform_op must be one of {DEFORM_OPS}, got {deform_op!r}")
    saved = (sampling.bilinear_sample, sampling.deform_attention_core)
    try:
        if deform_op == "custom":
            sampling.deform_attention_core = custom_deform_attention_core
        elif deform_op == "decomposed":
            sampling.bilinear_sample = gather_bilinear_sample
            sampling.deform_attention_core = gather_deform_attention_core
        yield
    finally:
        sampling.bilinear_sample, sampling.deform_attention_core = saved


# ---------------------------------------------------------------- GroupNorm numerics


def _group_norm_two_stage(self: nn.GroupNorm, x: torch.Tensor) -> torch.Tensor:
    """``nn.GroupNorm.forward`` with reductions onnxruntime computes accurately.

    x (N, C, *S): per group, the mean over S then over the group's channels (two
    ReduceMeans of ~10^4 and ~10^2 values instead of one of ~10^6), and the variance
    of the centred values (two-pass, no E[x^2] - E[x]^2 cancellation).
    """
    n, c = x.shape[0], x.shape[1]
    groups = self.num_groups
    xg = x.reshape(n, groups, c // groups, -1)  # (N, G, C/G, S)
    mean = xg.mean(-1, keepdim=True).mean(-2, keepdim=True)
    centred = xg - mean
    var = (centred * centred).mean(-1, keepdim=True).mean(-2, keepdim=True)
    y = (centred * torch.rsqrt(var + self.eps)).reshape(x.shape)
    if self.affine:
        shape = [1, c] + [1] * (x.dim() - 2)
        y = y * self.weight.reshape(shape) + self.bias.reshape(shape)
    return y


@contextlib.contextmanager
def precise_group_norm() -> Iterator[None]:
    """Swap ``nn.GroupNorm.forward`` for :func:`_group_norm_two_stage` while exporting."""
    saved = nn.GroupNorm.forward
    nn.GroupNorm.forward = _group_norm_two_stage
    try:
        yield
    finally:
        nn.GroupNorm.forward = saved


@contextlib.contextmanager
def export_patches(deform_op: str) -> Iterator[None]:
    """Every export-only substitution for one export: the deform op and the GroupNorm numerics."""
    with deform_op_patch(deform_op), precise_group_norm():
        yield
