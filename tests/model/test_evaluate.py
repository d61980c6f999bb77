"""Evaluation: the ONNX and PyTorch paths agree; the JSON has the documented layout."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from clients.world import RenderConfig, SynthDataset, write_dataset
from model.checkpoint import save_checkpoint
from model.config import get_config
from model.data import SampleTable
from model.evaluate import evaluate, load_planner
from model.network import ResWorld


@pytest.fixture(scope="module")
def small_world(tmp_path_factory):
    cfg = get_config("tiny")
    root = tmp_path_factory.mktemp("synth")
    render = RenderConfig(height=cfg.image.height, width=cfg.image.width)
    write_dataset(root / "data", num_scenes=2, seed=7, frames_per_scene=12, render=render, val_fraction=0.5)
    torch.manual_seed(0)
    model = ResWorld(cfg).eval()
    ckpt = save_checkpoint(model, root / "tiny.safetensors")
    from export.exporter import export_model

    export_model(cfg, root / "onnx", model=model, log=None)
    return root, cfg


def test_onnx_and_pytorch_eval_agree(small_world):
    root, cfg = small_world
    samples = SampleTable(SynthDataset(root / "data"), None, cfg.num_frames - 1, require_future=True)
    assert len(samples) > 0
    results = {}
    for name, path in (("torch", root / "tiny.safetensors"), ("onnx", root / "onnx")):
        planner, _ = load_planner(path)
        results[name] = evaluate(planner, samples)
    assert results["torch"]["samples"] == results["onnx"]["samples"] == len(samples)
    for a, b in zip(results["torch"]["rows"], results["onnx"]["rows"]):
        assert (a["method"], a["style"]) == (b["method"], b["style"])
        for key in ("1s", "2s", "3s", "avg"):
            assert abs(a["l2"][key] - b["l2"][key]) <= 1e-3


def test_eval_cli_writes_the_documented_json(small_world, tmp_path):
    root, _ = small_world
    out = tmp_path / "eval.json"
    subprocess.run(
        [sys.executable, "-m", "resworld.cli", "eval", "--model", str(root / "onnx"), "--data", str(root / "data"),
         "--split", "all", "--json", str(out)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    result = json.loads(out.read_text())
    assert {(r["method"], r["style"]) for r in result["rows"]} == {
        (m, s) for m in ("model", "constant_velocity", "stationary") for s in ("uniad", "vad")
    }
    for row in result["rows"]:
        assert set(row["l2"]) == set(row["collision"]) == {"1s", "2s", "3s", "avg"}
        assert all(np.isfinite(v) and v >= 0 for v in row["l2"].values())
    stationary = [r for r in result["rows"] if r["method"] == "stationary" and r["style"] == "uniad"][0]
    assert stationary["l2"]["3s"] >= stationary["l2"]["1s"]  # distance to a growing future


def test_ablation_cli_trains_and_tabulates_variants(small_world, tmp_path):
    root, _ = small_world
    subprocess.run(
        [sys.executable, "-m", "resworld.cli", "ablation", "--data", str(root / "data"), "--out", str(tmp_path),
         "--steps", "1", "--batch-size", "2", "--variants", "baseline,full+future"],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    result = json.loads((tmp_path / "ablation.json").read_text())
    assert [r["variant"] for r in result["rows"]] == ["baseline", "full+future"]
    for row in result["rows"]:
        assert np.isfinite(row["final_vad"]["l2_avg"]) and np.isfinite(row["prior_uniad"]["l2_avg"])
    baseline = result["rows"][0]  # no FGTR: the final trajectory is the prior
    assert baseline["final_uniad"]["l2_avg"] == baseline["prior_uniad"]["l2_avg"]
    assert (tmp_path / "full-future" / "ema.safetensors").is_file() and (tmp_path / "ablation.md").is_file()
