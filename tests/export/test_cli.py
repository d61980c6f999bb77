"""``resworld export``: a checkpoint through the old-opset path, bad arguments, a failing validation."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import onnx
import pytest
import torch

from export import specs
from resworld_runtime.manifest import MANIFEST_NAME, sha256_file
from resworld_runtime.loader import load_model
from model.checkpoint import load_checkpoint, save_checkpoint, state_dict_sha256
from model.config import get_config
from model.network import ResWorld
from resworld_cli import main


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(1)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    return save_checkpoint(ResWorld(get_config("tiny")).eval(), path, source="test")


def test_checkpoint_to_opset_17_decomposed_project(checkpoint, tmp_path, capsys):
    """The Gather-only, pre-18 path (TorchScript exporter), a temporal-mode override and B_future.

    No ``--config``: the checkpoint carries its own.
    """
    out = tmp_path / "model"
    argv = ["export", "--checkpoint", str(checkpoint), "--out", str(out), "--opset", "17",
            "--deform-op", "decomposed", "--temporal-mode", "project", "--with-bev-future"]  # fmt: skip
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "trained with temporal mode 'warp'" in captured.err
    assert "pipeline.final_trajectory" in captured.out and "exported resworld-tiny" in captured.out
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert (manifest["opset"], manifest["exporter"], manifest["deform_op"]) == (17, "torchscript", "decomposed")
    assert manifest["temporal_mode"] == "project" and manifest["trained"] is True
    assert manifest["weights_file_sha256"] == sha256_file(checkpoint)
    assert manifest["state_dict_sha256"] == state_dict_sha256(load_checkpoint(checkpoint)[1].state_dict())
    assert manifest["weights_source"] == "checkpoint tiny.safetensors"
    head = manifest["graphs"]["head"]
    assert [t["name"] for t in head["inputs"]] == ["bev", "can_bus", "command"]
    assert [t["name"] for t in head["outputs"]] == ["prior_trajectory", "final_trajectory", "bev_future"]
    assert set(manifest["parity"]["graphs"]["head"]) == {"prior_trajectory", "final_trajectory", "bev_future"}
    for name in ("image_stage", "bev_stage", "head"):
        model = onnx.load(str(out / f"{name}.onnx"))
        assert {o.version for o in model.opset_import if o.domain in ("", "ai.onnx")} == {17}
        assert Counter(n.op_type for n in model.graph.node)["GridSample"] == 0
    runtime = load_model(out)
    cfg = get_config("tiny").replace(flags__temporal_mode="project")
    feeds = specs.head_spec(cfg).make_inputs(4, np.random.default_rng(0))
    assert runtime.run("head", **feeds)["bev_future"].shape == (4, 64, 32, 32)


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--random-init", "--opset", "15"], "needs opset >= 16"),
        (["--random-init", "--opset", "13", "--deform-op", "decomposed"], "needs opset >= 14"),
        (["--random-init", "--exporter", "dynamo", "--opset", "17"], "opset >= 18 only"),
        (["--checkpoint", "/nonexistent.safetensors"], "no such file"),
    ],
)
def test_bad_arguments_exit_2(tmp_path, capsys, extra, message):
    assert main(["export", "--config", "tiny", "--out", str(tmp_path / "m"), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "m" / MANIFEST_NAME).exists()


def test_random_init_needs_a_config(tmp_path, capsys):
    assert main(["export", "--random-init", "--out", str(tmp_path / "m")]) == 2
    assert "--config: required with --random-init" in capsys.readouterr().err
    assert not (tmp_path / "m" / MANIFEST_NAME).exists()


def test_config_must_match_the_checkpoint(checkpoint, tmp_path, capsys):
    assert main(["export", "--config", "official", "--checkpoint", str(checkpoint), "--out", str(tmp_path)]) == 2
    assert "holds a 'tiny' model" in capsys.readouterr().err


def test_a_failed_validation_exits_1_without_manifest(tmp_path, capsys, monkeypatch):
    out = tmp_path / "model"
    out.mkdir()
    (out / MANIFEST_NAME).write_text("{}")  # a stale manifest from an earlier export must go too
    monkeypatch.setattr(specs, "FRUSTUM_ATOL", -1.0)  # nothing can pass
    argv = ["export", "--config", "tiny", "--random-init", "--out", str(out), "--opset", "17"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "ToleranceError" in err and "image_stage.frustum" in err and "no manifest written" in err
    assert not (out / MANIFEST_NAME).exists()


def test_subcommand_is_listed(capsys):
    assert main(["--help"]) == 0
    assert "export a model to ONNX stage graphs with a manifest" in capsys.readouterr().out
