"""The export-only substitutions compute what the model computes (sampling, GroupNorm numerics)."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from export import patches
from resworld_runtime import custom_ops
from export.exporter import _known_warnings_filtered
from model import sampling
from model.config import get_config
from model.network import ResWorld


def _grid(m: int, ho: int, wo: int, gen: torch.Generator) -> torch.Tensor:
    """Mostly inside [-1, 1], some outside, some exactly on pixel centres/edges, some huge."""
    grid = torch.rand(m, ho, wo, 2, generator=gen) * 3.0 - 1.5
    grid[0, 0, :4] = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [-1.0, 1.0]])
    grid[0, 1, :3] = torch.tensor([[1e7, 0.2], [-3e6, -0.1], [0.3, 1e5]])  # behind-camera projections
    return grid


def _core_inputs(gen: torch.Generator, b: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    heads, dh, h, w, q, p = 4, 8, 6, 9, 5, 3
    value = torch.randn(b, heads, dh, h, w, generator=gen)
    locations = torch.rand(b, q, heads, p, 2, generator=gen) * 1.4 - 0.2  # some outside [0, 1]
    weights = torch.rand(b, q, heads, p, generator=gen).softmax(-1)
    return value, locations, weights


def test_gather_sampler_matches_grid_sample():
    gen = torch.Generator().manual_seed(0)
    value = torch.randn(3, 5, 7, 11, generator=gen)
    grid = _grid(3, 4, 6, gen)
    ref = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    got = patches.gather_bilinear_sample(value, grid)
    assert got.shape == ref.shape
    torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)


def test_numpy_kernels_match_torch():
    gen = torch.Generator().manual_seed(1)
    value = torch.randn(3, 5, 7, 11, generator=gen)
    grid = _grid(3, 4, 6, gen)
    ref = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False).numpy()
    np.testing.assert_allclose(custom_ops.bilinear_sample(value.numpy(), grid.numpy()), ref, atol=1e-6, rtol=1e-5)

    value, locations, weights = _core_inputs(gen)
    ref = sampling.deform_attention_core(value, locations, weights).numpy()
    got = custom_ops.deform_attn(value.numpy(), locations.numpy(), weights.numpy())
    assert got.dtype == np.float32 and got.shape == ref.shape
    np.testing.assert_allclose(got, ref, atol=1e-6, rtol=1e-5)


def test_torch_custom_op_and_gather_core_match_model_core():
    value, locations, weights = _core_inputs(torch.Generator().manual_seed(2))
    ref = sampling.deform_attention_core(value, locations, weights)
    torch.testing.assert_close(torch.ops.resworld.deform_attn(value, locations, weights), ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(patches.gather_deform_attention_core(value, locations, weights), ref, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("deform_op", patches.DEFORM_OPS)
def test_patched_model_gives_the_same_trajectories(deform_op, inputs_factory):
    cfg = get_config("tiny")
    torch.manual_seed(0)
    model = ResWorld(cfg).eval()
    feeds = {k: torch.from_numpy(v) for k, v in inputs_factory(cfg, batch=2, seed=3).items()}
    with torch.no_grad():
        ref = model(**feeds)
        with patches.deform_op_patch(deform_op):
            got = model(**feeds)
    for name in ("prior_trajectory", "final_trajectory", "bev_future"):
        torch.testing.assert_close(getattr(got, name), getattr(ref, name), atol=1e-5, rtol=1e-5)


def test_patch_swaps_and_always_restores():
    originals = (sampling.bilinear_sample, sampling.deform_attention_core)
    with patches.deform_op_patch("decomposed"):
        assert sampling.bilinear_sample is patches.gather_bilinear_sample
        assert sampling.deform_attention_core is patches.gather_deform_attention_core
    with pytest.raises(RuntimeError, match="boom"):
        with patches.deform_op_patch("custom"):
            assert sampling.bilinear_sample is originals[0]  # custom replaces only the FGTR core
            assert sampling.deform_attention_core is patches.custom_deform_attention_core
            raise RuntimeError("boom")
    assert (sampling.bilinear_sample, sampling.deform_attention_core) == originals
    with pytest.raises(ValueError, match="deform_op"):
        with patches.deform_op_patch("bicubic"):
            pass


def test_two_stage_group_norm_equals_torch():
    norm = torch.nn.GroupNorm(2, 8, eps=1e-6)
    torch.nn.init.normal_(norm.weight)
    torch.nn.init.normal_(norm.bias)
    x = torch.randn(3, 8, 5, 7) + 2.0
    ref = norm(x)
    with patches.precise_group_norm():
        got = norm(x)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    assert torch.nn.GroupNorm.forward is not patches._group_norm_two_stage  # restored


def test_exported_group_norm_keeps_float32_accuracy_over_a_large_map(tmp_path):
    """GroupNorm(1, C) over C x L = 256 x 10 000 values (the official head's TokenFuser input).

    onnxruntime's InstanceNormalization (the plain export) loses ~1e-4; the patched
    export stays at float32 rounding.
    """
    import onnxruntime as ort

    norm = torch.nn.GroupNorm(1, 256, eps=1e-6).eval()
    x = torch.randn(2, 256, 10_000, generator=torch.Generator().manual_seed(0)) * 2.0 + 3.0
    with torch.no_grad():
        ref = torch.nn.functional.group_norm(x.double(), 1, norm.weight.double(), norm.bias.double(), 1e-6).numpy()
    errors = {}
    for name, patch in (("plain", contextlib.nullcontext()), ("patched", patches.precise_group_norm())):
        with patch, torch.no_grad(), _known_warnings_filtered():
            program = torch.onnx.export(norm, (x,), dynamo=True, opset_version=18, input_names=["x"], verbose=False)
        path = tmp_path / f"{name}.onnx"
        program.save(str(path), external_data=False)
        got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})[0]
        errors[name] = float(np.abs(got - ref).max())
    assert errors["patched"] < 5e-6 < errors["plain"], errors
