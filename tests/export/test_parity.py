"""Every stage of every deform-op export matches its PyTorch stage under onnxruntime, batch 1 and > 1."""

from __future__ import annotations

from collections import Counter

import numpy as np
import onnx
import pytest
import torch

from export import specs
from resworld_runtime.custom_ops import DEFORM_ATTN_OP, DOMAIN
from export.exporter import stage_module
from resworld_runtime.manifest import GRAPH_NAMES
from resworld_runtime.loader import load_model

DEFORM_OPS = ["gridsample", "custom", "decomposed"]


def _torch_outputs(module, spec, feeds):
    with torch.no_grad():
        out = module(*(torch.from_numpy(feeds[n]) for n in spec.input_names))
    out = out if isinstance(out, tuple) else (out,)
    return dict(zip(spec.output_names, (t.numpy() for t in out)))


@pytest.mark.parametrize("deform_op", DEFORM_OPS)
def test_each_stage_matches_pytorch(export_tiny, deform_op):
    exp = export_tiny("warp", deform_op)
    runtime = load_model(exp.model_dir)
    for name, spec in specs.graph_specs(exp.cfg).items():
        module = stage_module(exp.model, spec)  # unpatched: the real model
        for batch in (1, 3, 5):
            feeds = spec.make_inputs(batch, np.random.default_rng([7, batch]))  # not the exporter's inputs
            got = runtime.run(name, **feeds)
            ref = _torch_outputs(module, spec, feeds)
            for out in spec.outputs:
                assert got[out.name].shape == ref[out.name].shape == spec.concrete_shape(out.shape, batch)
                scale = float(np.abs(ref[out.name]).max())
                err = float(np.abs(got[out.name] - ref[out.name]).max())
                assert err <= out.tolerance(scale), f"{name}.{out.name} batch {batch}: {err:.3g}"
                assert err <= 1e-5 * max(scale, 1.0), f"{name}.{out.name} batch {batch}: {err:.3g} (far above measured)"


@pytest.mark.parametrize("deform_op", DEFORM_OPS)
def test_export_records_its_parity(export_tiny, deform_op):
    manifest = export_tiny("warp", deform_op).manifest
    assert manifest.parity["validated"] is True and manifest.parity["batches"] == [1, 3]
    for name, spec in specs.graph_specs(export_tiny("warp", deform_op).cfg).items():
        errors = manifest.parity["graphs"][name]
        assert set(errors) == set(spec.output_names)
        for err in errors.values():
            assert 0.0 <= err["max_abs"] <= err["tolerance"] and err["max_rel"] < 1e-4
    for err in manifest.parity["pipeline"].values():
        assert err["max_abs"] <= 1e-4


def _ops(path) -> Counter:
    model = onnx.load(str(path))
    return Counter(f"{n.domain}::{n.op_type}" if n.domain else n.op_type for n in model.graph.node)


@pytest.mark.parametrize("deform_op", DEFORM_OPS)
def test_graphs_use_the_chosen_sampling(export_tiny, deform_op):
    exp = export_tiny("warp", deform_op)
    ops = {name: _ops(exp.model_dir / f"{name}.onnx") for name in GRAPH_NAMES}
    custom = f"{DOMAIN}::{DEFORM_ATTN_OP}"
    if deform_op == "gridsample":
        assert ops["bev_stage"]["GridSample"] == 1  # view transform
        assert ops["head"]["GridSample"] == 2  # BEV warp + deformable attention
    elif deform_op == "custom":
        assert ops["head"][custom] == 1 and ops["head"]["GridSample"] == 1  # the warp keeps GridSample
        assert sum(ops["head"][k] for k in ops["head"] if "::" in k) == 1
    else:
        assert all(ops[name]["GridSample"] == 0 for name in GRAPH_NAMES)
        assert ops["bev_stage"]["Gather"] >= 4 and ops["head"]["Gather"] >= 8  # 4 corners per sampling
    for name in ("image_stage", "bev_stage"):
        assert custom not in ops[name]


def test_every_axis_but_batch_is_static(tiny_export):
    for name, graph in tiny_export.manifest.graphs.items():
        model = onnx.load(str(tiny_export.model_dir / graph.file))
        values = {v.name: v for v in list(model.graph.input) + list(model.graph.output)}
        for tensor in graph.inputs + graph.outputs:
            dims = values[tensor.name].type.tensor_type.shape.dim
            assert dims[0].dim_param == "batch", f"{name}.{tensor.name}"
            assert [d.dim_value for d in dims[1:]] == tensor.shape[1:], f"{name}.{tensor.name}"
