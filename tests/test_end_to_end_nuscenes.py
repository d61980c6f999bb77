"""The researcher's path for a released checkpoint, end to end on a nuScenes-format fixture:
``convert-checkpoint`` -> export -> ``resworld serve`` -> ``replay-nuscenes`` -> ``eval --nuscenes``.

The checkpoint is a synthetic one in the released layout (the MEGVII EMA container, every
key of the official module tree) at reduced widths and resolution, so that the whole path
runs in seconds: the key set is the official one, only the shapes are smaller. The plans
through the service must equal the offline PyTorch plans on the released pipeline's inputs.
"""

from __future__ import annotations

import json

import pytest

from tests.data.nuscenes_fixture import SCENE_NAME, Drive, lidar_lateral, write_fixture

NUM_SAMPLES = 8


def released_small_config():
    from model.config import get_config

    # the official flags (project mode, key camera vector, official residuals and reference
    # points, BGR), ResNet-50 and the official depths of every decoder; smaller widths and grids
    return get_config("official").replace(
        name="released-small",
        image__height=96, image__width=256, image__backbone_width=16, image__neck_channels=64,
        image__context_channels=32, image__aspp_mid_channels=16, image__depth_step=1.0,
        bev__rows=64, bev__cols=64, bev__encoder_channels=(32, 64, 128), bev__neck_mid_channels=64, bev__embed_dims=64,
        head__num_heads=4, head__num_points=4, head__ffn_dims=128, head__tokenlearner_hidden=32, head__fuser_hidden=32,
    )  # fmt: skip


def test_released_checkpoint_plans_through_the_service_as_offline(tmp_path):
    import torch
    from export.exporter import export_model
    from model.checkpoint import load_checkpoint
    from model.config import get_config
    from model.network import ResWorld
    from resworld_cli import main
    from resworld_fleet.process import ServerProcess

    cfg = released_small_config()
    torch.manual_seed(0)
    authors = ResWorld(cfg)
    assert set(authors.state_dict()) == set(ResWorld(get_config("official")).state_dict())  # the released key layout
    src = tmp_path / "epoch_12_ema.pth"
    torch.save({"epoch": 12, "state_dict": authors.state_dict(), "updates": 10560}, src)
    # the JSON names our conventions on purpose: conversion records the released ones whatever it says
    (tmp_path / "config.json").write_text(cfg.replace(can_bus_rotation="quaternion", can_bus_wrap_yaw=True).to_json())

    # 1. convert
    converted = tmp_path / "released-small.safetensors"
    assert main(["convert-checkpoint", str(src), str(converted), "--config-json", str(tmp_path / "config.json")]) == 0
    loaded_cfg, model = load_checkpoint(converted)
    assert (loaded_cfg.can_bus_rotation, loaded_cfg.can_bus_wrap_yaw) == ("released", False)

    # 2. export (TorchScript: seconds here; parity of the exporters is export's test)
    model_dir = tmp_path / "model"
    manifest = export_model(loaded_cfg, model_dir, model=model, exporter="torchscript", validate=False, log=None,
                            weights_source=f"checkpoint {converted.name}", trained=True)
    assert manifest.can_bus_rotation == "released" and "w, w, w, w" in manifest.conventions["can_bus_rotation"]

    # a left curve whose command differs between the ego-origin and the LiDAR-origin rules,
    # logged with w < 0 quaternions (the released [3:7] keeps the log's sign)
    drive = Drive(speed_mps=5.0, yaw_rate=0.082)
    fx = write_fixture(tmp_path / "nuscenes", num_samples=NUM_SAMPLES, image_wh=(320, 180), drive=drive, negate_ego_rotation=True)

    # 3. serve, 4. replay
    replayed = tmp_path / "replay.json"
    with ServerProcess(model_dir, {"RESWORLD_INTRA_OP_THREADS": "2"}) as server:
        assert main(["replay-nuscenes", "--dataroot", str(fx.root), "--scene", SCENE_NAME, "--url", server.url,
                     "--json", str(replayed)]) == 0  # fmt: skip

    # 5. offline evaluation on the released pipeline's inputs, compared with the service's plans
    evaluated = tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", str(converted), "--nuscenes", str(fx.root), "--scene", SCENE_NAME,
                 "--compare", str(replayed), "--json", str(evaluated)]) == 0  # fmt: skip
    result = json.loads(evaluated.read_text())
    assert result["max_abs_diff_to_reference_m"] <= 1e-4
    assert result["scored_frames"] == NUM_SAMPLES - 6

    # the commands are the released converter's: LiDAR origin, final (or last) future sample
    expected = []
    for i in range(NUM_SAMPLES):
        last = min(i + 6, NUM_SAMPLES - 1)
        x = lidar_lateral(drive, 0.5 * i, 0.5 * last)
        expected.append(0 if x >= 2 else 1 if x <= -2 else 2)
    assert [f["command"] for f in result["frames"]] == expected
    assert [f["command"] for f in json.loads(replayed.read_text())["frames"]] == [("right", "left", "straight")[c] for c in expected]
    assert expected[0] == 1 and expected[-1] == 2
    frames = json.loads(replayed.read_text())["frames"]
    assert -2.0 < frames[0]["gt_waypoints"][-1][0] < 0.0  # the ego origin stays inside 2 m: "straight" by the ego rule
