"""The residual-refinement head (``Flags.residual_refinement``) exports and matches PyTorch."""

from __future__ import annotations

import numpy as np
import pytest

from export import specs


@pytest.fixture(scope="module")
def residual_export(tmp_path_factory):
    import torch
    from export.exporter import export_model
    from model.config import get_config
    from model.network import ResWorld

    cfg = get_config("tiny").replace(flags__residual_refinement=True)
    torch.manual_seed(0)
    model = ResWorld(cfg).eval()
    with torch.no_grad():  # a trained-like correction: the fresh model's zero layer would hide the sum
        last = model.pts_bbox_head.ego_fut_decoder[-1]
        last.weight.normal_(0.0, 0.05)
        last.bias.normal_(0.0, 0.05)
    out = tmp_path_factory.mktemp("tiny-residual")
    manifest = export_model(cfg, out, model=model, seed=0, log=None)
    return cfg, model, out, manifest


def test_residual_head_matches_pytorch(residual_export):
    import torch
    import onnxruntime as ort

    cfg, model, out, manifest = residual_export
    assert manifest.config["flags"]["residual_refinement"] is True
    assert manifest.parity["validated"] is True
    for err in manifest.parity["pipeline"].values():
        assert err["max_abs"] <= 1e-4
    spec = specs.head_spec(cfg)
    session = ort.InferenceSession(str(out / manifest.graphs["head"].file), providers=["CPUExecutionProvider"])
    feeds = spec.make_inputs(2, np.random.default_rng(5))
    got = dict(zip(spec.output_names, session.run(spec.output_names, feeds)))
    with torch.no_grad():
        ref = model.pts_bbox_head(*(torch.from_numpy(feeds[i.name]) for i in spec.inputs))
    for name in ("prior_trajectory", "final_trajectory"):
        assert np.abs(got[name] - getattr(ref, name).numpy()).max() <= specs.TRAJECTORY_ATOL, name
    # the graph adds the correction: final differs from prior by the MLP's output, not by zero
    assert np.abs(got["final_trajectory"] - got["prior_trajectory"]).max() > 1e-3
