"""Official layout, checkpoint conversion and our safetensors round trip."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from safetensors.torch import save_file

from model.checkpoint import (
    FORMAT,
    CheckpointError,
    CheckpointMismatchError,
    convert_authors_checkpoint,
    load_checkpoint,
    read_authors_checkpoint,
    save_checkpoint,
)
from model.cli_info import model_info
from model.config import ResWorldConfig, get_config
from model.network import ResWorld

# reference section 2: entries (incl. BN buffers) and parameters per top-level prefix
OFFICIAL = {
    "img_backbone": (318, 23_508_032),
    "img_neck": (6, 3_933_696),
    "img_view_transformer": (104, 19_876_490),
    "pre_process_net": (26, 288_720),
    "img_bev_encoder_backbone": (78, 19_363_680),
    "img_bev_encoder_neck": (20, 7_293_696),
    "pts_bbox_head": (152, 6_501_924),
}
HEAD_PARTS = {
    "ego_fut_decoder": 132_098, "init_ego_fut_decoder": 132_098, "navi_embedding": 768, "navi_se": 131_584,
    "canbus_mlp": 70_656, "canbus_se": 131_584, "bev_fusion_conv": 1_769_728, "way_point": 9_216,
    "tokenlearner": 34_896, "res_tokenlearner": 34_896, "tokenfuser": 23_232, "latent_decoder": 1_581_312,
    "way_decoder": 527_104, "res_latent_decoder": 1_581_312, "col_attn": 180_928, "action_mln": 134_912,
    "positional_encoding": 25_600,
}  # fmt: skip


@pytest.fixture(scope="module")
def official():
    torch.manual_seed(0)
    return ResWorld(get_config("official"))


def test_official_matches_the_reference_module_table(official):
    info = model_info("official")
    assert info["state_dict_entries"] == 704
    assert info["parameters"] == 80_766_238
    assert {k: (v["entries"], v["parameters"]) for k, v in info["prefixes"].items()} == OFFICIAL
    head = official.pts_bbox_head
    assert {name: sum(p.numel() for p in m.parameters()) for name, m in head.named_children() if name in HEAD_PARTS} == HEAD_PARTS


def test_official_key_shapes_spot_checks(official):
    sd = official.state_dict()
    expect = {
        "img_view_transformer.depth_net.bn.running_mean": (27,),
        "img_view_transformer.depth_net.depth_conv.3.aspp2.atrous_conv.weight": (96, 512, 3, 3),
        "img_view_transformer.depth_net.depth_conv.3.global_avg_pool.1.weight": (96, 512, 1, 1),
        "img_view_transformer.depth_net.depth_conv.3.conv1.weight": (512, 480, 1, 1),
        "img_view_transformer.depth_net.depth_head.weight": (68, 512, 1, 1),
        "pre_process_net.layers.0.0.downsample.bias": (80,),
        "img_bev_encoder_backbone.layers.2.0.downsample.weight": (640, 320, 3, 3),
        "img_bev_encoder_neck.up2.4.bias": (256,),
        "img_bev_encoder_neck.conv.0.weight": (512, 800, 3, 3),
        "img_neck.lateral_convs.1.conv.weight": (512, 2048, 1, 1),
        "pts_bbox_head.latent_decoder.layers.2.attentions.0.attn.in_proj_weight": (768, 256),
        "pts_bbox_head.way_decoder.layers.0.ffns.0.layers.0.0.weight": (512, 256),
        "pts_bbox_head.col_attn.sampling_offsets.weight": (128, 256),
        "pts_bbox_head.positional_encoding.row_embed.weight": (100, 128),
        "pts_bbox_head.tokenfuser.dense.weight": (64, 16),
        "pts_bbox_head.bev_fusion_conv.conv.weight": (256, 768, 3, 3),
        "img_backbone.layer4.0.downsample.0.weight": (2048, 1024, 1, 1),
        "img_backbone.layer1.0.bn1.num_batches_tracked": (),
    }
    for key, shape in expect.items():
        assert tuple(sd[key].shape) == shape, key


def test_authors_checkpoint_converts_and_loads_strictly(official, tmp_path):
    sd = {k: v.clone() for k, v in official.state_dict().items()}
    sd["img_neck.fpn_convs.0.conv.bias"].fill_(0.25)  # a value we can find again
    src = tmp_path / "epoch_12_ema.pth"
    torch.save({"epoch": 12, "state_dict": sd, "updates": 10560}, src)
    dst = tmp_path / "converted.safetensors"
    report = convert_authors_checkpoint(src, dst, get_config("official"))
    assert report.ok and not report.lines()
    cfg, model = load_checkpoint(dst)
    assert cfg == get_config("official")
    assert torch.all(model.state_dict()["img_neck.fpn_convs.0.conv.bias"] == 0.25)


def test_conversion_reports_every_bad_key(official, tmp_path):
    sd = {f"module.{k}": v for k, v in official.state_dict().items()}  # DDP prefix is stripped
    del sd["module.pts_bbox_head.way_point.weight"]
    sd["module.pts_bbox_head.extra.weight"] = torch.zeros(3)
    sd["module.pts_bbox_head.navi_embedding.weight"] = torch.zeros(4, 256)
    src = tmp_path / "bad.pth"
    torch.save({"meta": {}, "state_dict": sd}, src)
    with pytest.raises(CheckpointError) as err:
        convert_authors_checkpoint(src, tmp_path / "x.safetensors", get_config("official"))
    text = str(err.value)
    assert "missing    pts_bbox_head.way_point.weight" in text
    assert "unexpected module.pts_bbox_head.extra.weight" in text
    assert "mis-shaped pts_bbox_head.navi_embedding.weight: checkpoint [4, 256] vs model [3, 256]" in text


def test_arbitrary_pickles_are_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    src = tmp_path / "evil.pth"
    torch.save({"state_dict": {"x": Evil()}}, src)
    with pytest.raises(CheckpointError, match="tensors-only"):
        read_authors_checkpoint(src)


def test_safetensors_round_trip_keeps_config_and_weights(tmp_path):
    torch.manual_seed(1)
    cfg = get_config("tiny").replace(flags__residuals="official")
    model = ResWorld(cfg)
    path = save_checkpoint(model, tmp_path / "tiny.safetensors", source="test")
    cfg2, loaded = load_checkpoint(path)
    assert cfg2 == cfg and isinstance(cfg2, ResWorldConfig)
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k


def test_load_lists_every_missing_unexpected_and_misshaped_key(tmp_path):
    torch.manual_seed(1)
    model = ResWorld(get_config("tiny"))
    good = save_checkpoint(model, tmp_path / "good.safetensors")
    _, loaded = load_checkpoint(good)
    assert torch.equal(loaded.state_dict()["pts_bbox_head.way_point.weight"], model.state_dict()["pts_bbox_head.way_point.weight"])

    tensors = {k: v.contiguous() for k, v in model.state_dict().items()}
    del tensors["pts_bbox_head.way_point.weight"]
    tensors["pts_bbox_head.extra.weight"] = torch.zeros(3)
    shape = tuple(tensors["img_neck.fpn_convs.0.conv.bias"].shape)
    tensors["img_neck.fpn_convs.0.conv.bias"] = torch.zeros(shape[0] + 1)
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata={"format": FORMAT, "config": model.cfg.to_json()})
    with pytest.raises(CheckpointMismatchError) as err:
        load_checkpoint(bad)
    report = err.value.report
    assert report.missing == ["pts_bbox_head.way_point.weight"]
    assert report.unexpected == ["pts_bbox_head.extra.weight"]
    assert report.mismatched == [("img_neck.fpn_convs.0.conv.bias", (shape[0] + 1,), shape)]
    text = str(err.value)
    assert "missing    pts_bbox_head.way_point.weight" in text
    assert "unexpected pts_bbox_head.extra.weight" in text
    assert f"mis-shaped img_neck.fpn_convs.0.conv.bias: checkpoint [{shape[0] + 1}] vs model [{shape[0]}]" in text
    assert isinstance(err.value, CheckpointError)


def test_model_info_cli_json():
    out = subprocess.run(
        [sys.executable, "-m", "resworld_cli", "model-info", "--config", "tiny", "--json"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    info = json.loads(out.stdout)
    assert info["state_dict_entries"] == sum(v["entries"] for v in info["prefixes"].values())
    assert info["parameters"] == sum(p.numel() for p in ResWorld(get_config("tiny")).parameters())


def test_config_json_round_trip_and_errors():
    for name in ("tiny", "official"):
        cfg = get_config(name)
        assert ResWorldConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="unknown config keys"):
        ResWorldConfig.from_dict({"nope": 1})
    with pytest.raises(ValueError, match="unknown config"):
        get_config("huge")
