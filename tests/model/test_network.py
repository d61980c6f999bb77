"""Shapes, gradients and stage composition of the network."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.config import get_config
from model.loss import resworld_loss
from model.network import ResWorld
from tests.conftest import make_inputs


def to_torch(inputs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()}


@pytest.fixture(scope="module", params=["warp", "project"])
def tiny(request):
    torch.manual_seed(0)
    cfg = get_config("tiny").replace(flags__temporal_mode=request.param)
    return cfg, ResWorld(cfg).eval()


def test_tiny_shapes_and_finite(tiny):
    cfg, model = tiny
    x = to_torch(make_inputs(cfg, batch=2))
    with torch.no_grad():
        out = model(**x)
    rows, cols = cfg.bev.head_size
    assert out.prior_trajectory.shape == (2, 3, 6, 2)
    assert out.final_trajectory.shape == (2, 3, 6, 2)
    assert out.bev_future.shape == (2, cfg.bev.embed_dims, rows, cols)
    for t in out:
        assert torch.isfinite(t).all()


def test_stage_composition_is_bit_exact(tiny):
    """image -> bev -> head, called stage by stage, equals ResWorld.forward exactly."""
    cfg, model = tiny
    x = to_torch(make_inputs(cfg, batch=1, seed=3))
    with torch.no_grad():
        offline = model(**x)
        from model.network import frame_transforms

        b, t = x["images"].shape[:2]
        frame_to_current, cam_to_current = frame_transforms(x["ego_to_global"], x["cam_to_ego"])
        bevs = []
        for f in range(t):
            cam_vec = x["cam_to_ego"][:, 0] if cfg.flags.camera_vector == "key" else x["cam_to_ego"][:, f]
            img = model.image_stage(x["images"][:, f], x["intrinsics"][:, f], cam_vec, x["post_rot"][:, f], x["post_tran"][:, f])
            target = cam_to_current[:, f] if cfg.flags.temporal_mode == "project" else x["cam_to_ego"][:, f]
            bevs.append(model.bev_stage(img.frustum, x["intrinsics"][:, f], target, x["post_rot"][:, f], x["post_tran"][:, f]).bev)
        warp = frame_to_current if cfg.flags.temporal_mode == "warp" else None
        staged = model.head(torch.stack(bevs, 1), x["can_bus"], x["command"], warp)
    assert torch.equal(staged.prior_trajectory, offline.prior_trajectory)
    assert torch.equal(staged.final_trajectory, offline.final_trajectory)


RELEASED_PREFIXES = {
    "img_backbone", "img_neck", "img_view_transformer", "pre_process_net",
    "img_bev_encoder_backbone", "img_bev_encoder_neck", "pts_bbox_head",
}  # fmt: skip


def test_stages_are_views_under_plain_module_machinery():
    """Stage views share the model's submodules; .to/.train/.eval/.parameters/state_dict are nn.Module's own."""
    torch.manual_seed(0)
    model = ResWorld(get_config("tiny"))
    params = list(model.parameters())
    assert len(params) == len({id(p) for p in params})  # each parameter once
    keys = list(model.state_dict())
    assert {k.split(".")[0] for k in keys} == RELEASED_PREFIXES  # stage constants add no entries
    assert sum(p.numel() for p in params) == sum(
        v.numel() for k, v in model.state_dict().items() if v.is_floating_point() and "running_" not in k
    )

    image, bev = model.image_stage, model.bev_stage
    model_params = {id(p) for p in params}
    assert {id(p) for p in image.parameters()} | {id(p) for p in bev.parameters()} <= model_params
    assert image.img_backbone is model.img_backbone and bev.img_bev_encoder_neck is model.img_bev_encoder_neck
    assert {id(p) for p in image.parameters()}.isdisjoint({id(p) for p in bev.parameters()})

    model.eval()
    assert not model.image_stage.training and not model.bev_stage.training
    assert not any(m.training for m in model.modules())
    model.train()
    assert model.image_stage.training and all(m.training for m in model.bev_stage.modules())

    model.to(torch.float64)  # nn.Module._apply, unmodified: moves the stages' constants too
    image, bev = model.image_stage, model.bev_stage
    assert image.normalise.mean.dtype == torch.float64 and bev.grid.points.dtype == torch.float64
    assert image.img_neck.fpn_convs[0].conv.weight.dtype == torch.float64
    assert list(model.state_dict()) == keys


def test_gradient_reaches_every_part():
    torch.manual_seed(0)
    cfg = get_config("tiny")
    model = ResWorld(cfg).train()
    x = to_torch(make_inputs(cfg, batch=2, seed=1))
    out = model(**x)
    gt = torch.randn(2, 6, 2)
    loss = resworld_loss(cfg, out, gt, x["command"], torch.ones(2, 6, dtype=torch.bool)).total
    loss.backward()
    head = model.pts_bbox_head
    parts = {
        "tokenlearner": head.tokenlearner,
        "res_tokenlearner (TR-World)": head.res_tokenlearner,
        "res_latent_decoder (TR-World)": head.res_latent_decoder,
        "action_mln (TR-World)": head.action_mln,
        "tokenfuser": head.tokenfuser,
        "col_attn (FGTR)": head.col_attn,
        "ego_fut_decoder (FGTR)": head.ego_fut_decoder,
        "image backbone": model.img_backbone,
    }
    for name, module in parts.items():
        grads = [p.grad for p in module.parameters() if p.requires_grad]
        assert grads and all(g is not None for g in grads), f"no gradient in {name}"
        assert any(float(g.abs().sum()) > 0 for g in grads), f"zero gradient in {name}"


def test_ablation_switches_change_the_graph():
    torch.manual_seed(0)
    cfg = get_config("tiny")
    x = to_torch(make_inputs(cfg, batch=1, seed=2))
    base = cfg.replace(flags__use_tr_world=False, flags__use_fgtr=False)
    model = ResWorld(base).eval()
    with torch.no_grad():
        out = model(**x)
    assert torch.equal(out.final_trajectory, out.prior_trajectory)  # no FGTR: final = prior
    torch.manual_seed(0)
    full = ResWorld(cfg).eval()
    full.load_state_dict(model.state_dict())
    with torch.no_grad():
        out_full = full(**x)
    assert torch.equal(out_full.prior_trajectory, out.prior_trajectory)  # same prior branch
    assert not torch.equal(out_full.final_trajectory, out.final_trajectory)
    torch.manual_seed(0)
    world_only = ResWorld(cfg.replace(flags__use_fgtr=False)).eval()  # "+TR-World": B_future read unguided
    world_only.load_state_dict(model.state_dict())
    seen = {}
    original = world_only.pts_bbox_head.reference_points
    world_only.pts_bbox_head.reference_points = lambda w: (seen.update(wp=w), original(w))[1]
    with torch.no_grad():
        out_world = world_only(**x)
    assert torch.equal(seen["wp"], torch.zeros_like(seen["wp"]))  # around the ego, not the prior
    assert not torch.equal(out_world.final_trajectory, out_world.prior_trajectory)


def test_frame_order_matters():
    """Swapping history frames changes the plan: the temporal path is live."""
    torch.manual_seed(0)
    cfg = get_config("tiny")
    model = ResWorld(cfg).eval()
    x = to_torch(make_inputs(cfg, batch=1, seed=4))
    y = {k: v.clone() for k, v in x.items()}
    for key in ("images",):
        y[key] = x[key][:, [0, 2, 1]]
    with torch.no_grad():
        a, b = model(**x), model(**y)
    assert not torch.allclose(a.final_trajectory, b.final_trajectory)


def test_official_forward_runs():
    torch.manual_seed(0)
    cfg = get_config("official")
    model = ResWorld(cfg).eval()
    x = to_torch(make_inputs(cfg, batch=1))
    with torch.no_grad():
        out = model(**x)
    assert out.final_trajectory.shape == (1, 3, 6, 2)
    assert out.bev_future.shape == (1, 256, 100, 100)
    assert all(torch.isfinite(t).all() for t in out)


def test_residual_refinement_adds_the_mlp_output_to_the_prior():
    """Flag on: same state_dict keys, final = prior + (what the released design would output)."""
    cfg = get_config("tiny")
    x = to_torch(make_inputs(cfg, batch=2, seed=3))
    torch.manual_seed(0)
    released = ResWorld(cfg).eval()
    torch.manual_seed(0)
    residual = ResWorld(cfg.replace(flags__residual_refinement=True)).eval()
    assert residual.state_dict().keys() == released.state_dict().keys()
    # a fresh flagged model starts from final = prior: its correction layer is zero
    with torch.no_grad():
        start = residual(**x)
    assert torch.equal(start.final_trajectory, start.prior_trajectory)
    residual.load_state_dict(released.state_dict())
    with torch.no_grad():
        a, b = released(**x), residual(**x)
    assert torch.equal(a.prior_trajectory, b.prior_trajectory)
    assert not torch.allclose(b.final_trajectory, b.prior_trajectory)
    torch.testing.assert_close(b.final_trajectory, b.prior_trajectory + a.final_trajectory, rtol=0, atol=1e-6)
    # the released flags keep it off
    assert not get_config("official").flags.residual_refinement and not cfg.flags.residual_refinement
