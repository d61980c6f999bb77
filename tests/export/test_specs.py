"""The declarative graph specs: the architecture contract's names and shapes, realistic dummy inputs."""

from __future__ import annotations

import numpy as np
import pytest

from export import specs
from resworld_runtime.manifest import GRAPH_NAMES
from model.config import get_config
from resworld.geometry import check_rigid

CONTRACT = {  # docs/architecture.md, "The three stages"
    "image_stage": (["images", "intrinsics", "cam_to_ego", "post_rot", "post_tran"], ["frustum"]),
    "bev_stage": (["frustum", "intrinsics", "cam_to_target", "post_rot", "post_tran"], ["bev"]),
}


@pytest.mark.parametrize("mode", ["warp", "project"])
def test_names_follow_the_stage_contract(mode):
    cfg = get_config("tiny").replace(flags__temporal_mode=mode)
    graphs = specs.graph_specs(cfg)
    assert list(graphs) == list(GRAPH_NAMES)
    for name, (inputs, outputs) in CONTRACT.items():
        assert graphs[name].input_names == inputs and graphs[name].output_names == outputs
    head_inputs = ["bev", "can_bus", "command"] + (["frame_to_current"] if mode == "warp" else [])
    assert graphs["head"].input_names == head_inputs
    assert graphs["head"].output_names == ["prior_trajectory", "final_trajectory"]
    assert specs.head_spec(cfg, with_bev_future=True).output_names[-1] == "bev_future"
    for spec in graphs.values():
        for tensor in spec.inputs + spec.outputs:
            assert tensor.shape[0] == specs.BATCH and all(isinstance(d, int) for d in tensor.shape[1:])
    assert all(o.atol == specs.TRAJECTORY_ATOL == 1e-4 and o.rtol == 0 for o in graphs["head"].outputs)


@pytest.mark.parametrize("config", ["tiny", "official"])
@pytest.mark.parametrize("batch", [1, 3])
def test_dummy_inputs_match_their_specs(config, batch):
    cfg = get_config(config).replace(flags__temporal_mode="warp")
    for spec in specs.graph_specs(cfg).values():
        feeds = spec.make_inputs(batch, np.random.default_rng(0))
        assert list(feeds) == spec.input_names
        for tensor in spec.inputs:
            assert feeds[tensor.name].dtype == np.dtype(tensor.dtype), tensor.name
            assert feeds[tensor.name].shape == spec.concrete_shape(tensor.shape, batch), tensor.name


def test_dummy_inputs_are_realistic():
    cfg = get_config("tiny")
    rng = np.random.default_rng(0)
    image = specs.image_stage_spec(cfg).make_inputs(2, rng)
    bev = specs.bev_stage_spec(cfg).make_inputs(2, rng)
    head = specs.head_spec(cfg).make_inputs(2, rng)
    for t in list(image["cam_to_ego"].reshape(-1, 4, 4)) + list(bev["cam_to_target"].reshape(-1, 4, 4)):
        assert check_rigid(t) is None
    for t in head["frame_to_current"].reshape(-1, 4, 4):
        assert check_rigid(t) is None
    assert np.allclose(head["frame_to_current"][:, 0], np.eye(4), atol=1e-6)  # the current frame itself
    assert np.linalg.norm(head["frame_to_current"][:, 1:, :3, 3], axis=-1).min() > 0.5  # the ego moved
    # the principal point lands inside the network image after the resize + crop
    k, rot, tran = image["intrinsics"], image["post_rot"], image["post_tran"]
    centre = np.einsum("bnij,bnj->bni", rot, np.stack([k[..., 0, 2], k[..., 1, 2], np.ones_like(k[..., 0, 2])], -1)) + tran
    assert (centre[..., 0] > 0).all() and (centre[..., 0] < cfg.image.width).all()
    assert (centre[..., 1] > 0).all() and (centre[..., 1] < cfg.image.height).all()
    assert image["images"].dtype == np.uint8 and image["images"].std() > 20
    assert set(np.unique(head["command"])) <= {0, 1, 2}
    # frustum: depth probabilities x context, so its sum over depth is the column sum of the context
    assert np.isfinite(bev["frustum"]).all() and bev["frustum"].std() > 0.01
