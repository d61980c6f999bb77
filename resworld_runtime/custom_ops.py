"""onnxruntime kernel of the ``ResWorldDeformAttn`` custom node, numpy only (no torch).

``--deform-op custom`` exports FGTR's deformable attention core
(:func:`model.sampling.deform_attention_core`) as one node in the
onnxruntime-extensions domain ``ai.onnx.contrib``. The kernel is an
onnxruntime-extensions Python op (``onnx_op``): importing this module defines it,
:func:`register` adds the extensions library to a ``SessionOptions`` so that
sessions built from those options resolve the node. A plain
``InferenceSession`` refuses such a graph ("is not a registered function/op").

The math is the model's: bilinear sampling with zero padding and
``align_corners=False`` (``F.grid_sample`` semantics) of per-head value maps at
sampling locations in [0, 1], weighted by the attention weights and summed over
the points.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from resworld_runtime.manifest import CUSTOM_DOMAIN, ManifestError

DOMAIN = CUSTOM_DOMAIN  # "ai.onnx.contrib", fixed by onnxruntime-extensions for Python ops
DEFORM_ATTN_OP = "ResWorldDeformAttn"
PROVIDER = "onnxruntime-extensions"
OPS = (DEFORM_ATTN_OP,)


class CustomOpError(ManifestError):
    """A manifest names custom ops this runtime cannot provide."""


def manifest_entry() -> dict[str, Any]:
    """What a manifest's ``custom_ops`` holds for a ``custom`` export."""
    return {"domain": DOMAIN, "ops": list(OPS), "provider": PROVIDER}


def bilinear_sample(value: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``F.grid_sample(value, grid, "bilinear", "zeros", align_corners=False)`` in numpy.

    value (M, C, H, W), grid (M, Ho, Wo, 2) (x = column, y = row, in [-1, 1])
    -> (M, C, Ho, Wo), float32.
    """
    m, c, h, w = value.shape
    _, ho, wo, _ = grid.shape
    x = ((grid[..., 0].astype(np.float32) + 1.0) * w - 1.0) * 0.5
    y = ((grid[..., 1].astype(np.float32) + 1.0) * h - 1.0) * 0.5
    x = np.clip(x, -1.0, float(w))  # far points: keep integer casts small, weights stay 0
    y = np.clip(y, -1.0, float(h))
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    flat = np.ascontiguousarray(value.transpose(0, 2, 3, 1)).reshape(m * h * w, c)
    base = (np.arange(m) * (h * w)).reshape(m, 1, 1)
    out = np.zeros((m, ho, wo, c), dtype=np.float32)
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            xi, yi = x0 + dx, y0 + dy
            valid = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
            index = base + np.clip(yi, 0, h - 1).astype(np.int64) * w + np.clip(xi, 0, w - 1).astype(np.int64)
            weight = (wx * wy * valid).astype(np.float32)[..., None]
            out += flat[index.reshape(-1)].reshape(m, ho, wo, c) * weight
    return out.transpose(0, 3, 1, 2)


def deform_attn(value: np.ndarray, locations: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The deformable attention core.

    value (B, heads, dh, H, W), locations (B, Q, heads, P, 2) in [0, 1],
    weights (B, Q, heads, P) -> (B, Q, heads * dh), float32.
    """
    b, heads, dh, h, w = value.shape
    q, p = locations.shape[1], locations.shape[3]
    grid = (2.0 * locations.astype(np.float32) - 1.0).transpose(0, 2, 1, 3, 4).reshape(b * heads, q, p, 2)
    sampled = bilinear_sample(value.reshape(b * heads, dh, h, w), grid)  # (B*heads, dh, Q, P)
    attn = weights.astype(np.float32).transpose(0, 2, 1, 3).reshape(b * heads, 1, q, p)
    out = (sampled * attn).sum(-1)  # (B*heads, dh, Q)
    return np.ascontiguousarray(out.reshape(b, heads * dh, q).transpose(0, 2, 1), dtype=np.float32)


_KERNELS_DEFINED = False


def _define_kernels() -> None:
    """Declare the Python op to onnxruntime-extensions (once per process)."""
    global _KERNELS_DEFINED
    if _KERNELS_DEFINED:
        return
    from onnxruntime_extensions import PyCustomOpDef, onnx_op

    f32 = PyCustomOpDef.dt_float
    onnx_op(op_type=DEFORM_ATTN_OP, inputs=[f32, f32, f32], outputs=[f32])(deform_attn)
    _KERNELS_DEFINED = True


def register(session_options: Any, custom_ops: dict[str, Any]) -> None:
    """Make ``session_options`` resolve the custom nodes a manifest names.

    Raises:
        CustomOpError: the entry names another provider, domain or op, or
            onnxruntime-extensions is not installed.
    """
    provider, domain = custom_ops.get("provider"), custom_ops.get("domain")
    if provider != PROVIDER:
        raise CustomOpError(f"custom_ops.provider {provider!r} is not supported (this runtime provides {PROVIDER!r})")
    if domain != DOMAIN:
        raise CustomOpError(f"custom_ops.domain {domain!r} is not supported (expected {DOMAIN!r})")
    unknown = sorted(set(custom_ops.get("ops", [])) - set(OPS))
    if unknown:
        raise CustomOpError(f"custom ops {unknown} have no kernel here (known: {list(OPS)})")
    try:
        from onnxruntime_extensions import get_library_path
    except ImportError as exc:
        raise CustomOpError("the model needs onnxruntime-extensions (pip install onnxruntime-extensions)") from exc
    _define_kernels()
    session_options.register_custom_ops_library(get_library_path())
