"""Evaluation: the ONNX and PyTorch paths agree; the JSON has the documented layout, with the
prior trajectory as its own row; training runs from the command line (future supervision)."""

from __future__ import annotations

import inspect
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from resworld_data.world import RenderConfig, SynthDataset, write_dataset
from model.checkpoint import save_checkpoint
from resworld_data.samples import SampleTable
from model.evaluate import evaluate, load_planner, markdown_table, refinement_gain, refinement_interval
from model.network import ResWorld
from resworld_runtime.offline import INPUT_KEYS, plan_offline


@pytest.fixture(scope="module")
def small_world(tmp_path_factory, export_tiny):
    """Two small synthetic scenes, the seeded random-init tiny model as a checkpoint and its export."""
    exported = export_tiny("warp")
    cfg = exported.cfg
    root = tmp_path_factory.mktemp("synth")
    render = RenderConfig(height=cfg.image.height, width=cfg.image.width)
    write_dataset(root / "data", num_scenes=2, seed=7, frames_per_scene=12, render=render, val_fraction=0.5)
    save_checkpoint(exported.model, root / "tiny.safetensors")
    shutil.copytree(exported.model_dir, root / "onnx")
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
        [sys.executable, "-m", "resworld_cli", "eval", "--model-dir", str(root / "onnx"), "--data", str(root / "data"),
         "--split", "all", "--json", str(out)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    result = json.loads(out.read_text())
    methods = ["model", "prior", "constant_velocity", "ego_mlp", "stationary"]  # the ego-status MLP by default
    assert {(r["method"], r["style"]) for r in result["rows"]} == {(m, s) for m in methods for s in ("uniad", "vad")}
    assert [r["method"] for r in result["rows"]][::2] == methods
    for row in result["rows"]:
        assert set(row["l2"]) == set(row["collision"]) == {"1s", "2s", "3s", "avg"}
        assert all(np.isfinite(v) and v >= 0 for v in row["l2"].values())
    stationary = [r for r in result["rows"] if r["method"] == "stationary" and r["style"] == "uniad"][0]
    assert stationary["l2"]["3s"] >= stationary["l2"]["1s"]  # distance to a growing future


def test_ablation_cli_trains_each_variant_per_seed_and_tabulates_mean_and_spread(small_world, tmp_path):
    root, _ = small_world
    command = [sys.executable, "-m", "resworld_cli", "ablation", "--data", str(root / "data"), "--out", str(tmp_path),
               "--steps", "1", "--batch-size", "2", "--variants", "baseline,full+future", "--seeds", "0,1", "--threads", "1"]
    subprocess.run(command, check=True, capture_output=True, text=True)
    result = json.loads((tmp_path / "ablation.json").read_text())
    assert [(r["variant"], r["seed"]) for r in result["rows"]] == [("baseline", 0), ("baseline", 1), ("full+future", 0), ("full+future", 1)]
    for row in result["rows"]:
        assert np.isfinite(row["final_vad_l2"]) and np.isfinite(row["prior_uniad_l2"])
        assert row["gain_vad_pct"] == pytest.approx(100 * (row["final_vad_l2"] - row["prior_vad_l2"]) / row["prior_vad_l2"])
    baseline = result["rows"][0]  # no FGTR: the final trajectory is the prior
    assert baseline["final_uniad_l2"] == baseline["prior_uniad_l2"] and baseline["gain_vad_pct"] == 0.0
    assert result["rows"][2]["final_vad_l2"] != result["rows"][3]["final_vad_l2"]  # the seeds train different models
    full = result["variants"][1]
    values = [r["final_vad_l2"] for r in result["rows"][2:]]
    assert full["variant"] == "full+future" and full["seeds"] == [0, 1]
    assert full["final_vad_l2"] == pytest.approx({"mean": np.mean(values), "min": min(values), "max": max(values)})
    table = (tmp_path / "ablation.md").read_text()
    assert f"{np.mean(values):.3f} ({max(values) - min(values):.3f})" in table and "seeds 0, 1" in table
    assert (tmp_path / "full-future-s1" / "ema.safetensors").is_file()

    # run again: every run is complete, so nothing trains and the table is the same
    again = subprocess.run(command, check=True, capture_output=True, text=True)
    assert "step 1/1 (" not in again.stdout and "resuming" in again.stdout
    rows_again = json.loads((tmp_path / "ablation.json").read_text())["rows"]
    assert [{**r, "train_min": 0} for r in rows_again] == [{**r, "train_min": 0} for r in result["rows"]]


def test_input_keys_are_the_arguments_of_both_planners():
    # the one list of input names drives both paths: it must be their parameters, in order
    assert tuple(inspect.signature(ResWorld.forward).parameters)[1:] == INPUT_KEYS
    assert tuple(inspect.signature(plan_offline).parameters)[2:] == INPUT_KEYS


def test_prior_row_is_computed_from_the_prior_trajectory(small_world):
    root, cfg = small_world
    samples = SampleTable(SynthDataset(root / "data"), None, cfg.num_frames - 1, require_future=True)
    by_input = {s["images"].tobytes(): s for s in samples}

    def planner(batch):
        # final = the GT (commanded mode), prior = standing still: the rows must follow
        gt = np.stack([by_input[img.tobytes()]["gt_future"] for img in batch["images"]])
        final = np.repeat(gt[:, None], 3, axis=1)
        assert set(batch) == set(INPUT_KEYS)
        return {"final_trajectory": final, "prior_trajectory": np.zeros_like(final)}

    rows = {(r["method"], r["style"]): r for r in evaluate(planner, samples)["rows"]}
    for style in ("uniad", "vad"):
        assert all(v == 0.0 for v in rows[("model", style)]["l2"].values())
        assert rows[("prior", style)]["l2"] == rows[("stationary", style)]["l2"]
        assert rows[("prior", style)]["collision"] == rows[("stationary", style)]["collision"]
    # a planner that gives only the final trajectory has no prior row
    only_final = evaluate(lambda batch: planner(batch)["final_trajectory"], samples)
    assert "prior" not in {r["method"] for r in only_final["rows"]} and refinement_gain(only_final) is None


def test_model_rows_differ_where_the_refinement_changes_the_plan(small_world):
    root, cfg = small_world
    samples = SampleTable(SynthDataset(root / "data"), None, cfg.num_frames - 1, require_future=True)
    planner, _ = load_planner(root / "tiny.safetensors")
    result = evaluate(planner, samples)
    rows = {(r["method"], r["style"]): r for r in result["rows"]}
    batch = {k: np.stack([np.asarray(samples[i][k]) for i in range(2)]) for k in INPUT_KEYS}
    out = planner(batch)
    assert not np.allclose(out["final_trajectory"], out["prior_trajectory"])  # the random refinement moves the plan
    assert rows[("model", "uniad")]["l2"] != rows[("prior", "uniad")]["l2"]
    gain = refinement_gain(result)
    assert gain["final_l2_avg"] == rows[("model", "uniad")]["l2"]["avg"] and gain["prior_l2_avg"] == rows[("prior", "uniad")]["l2"]["avg"]
    assert "Refinement (model against its own prior" in markdown_table(result)
    for style in ("uniad", "vad"):  # the interval's point estimate is the rows' change
        interval = result["refinement"][style]
        assert interval["change_pct"] == pytest.approx(refinement_gain(result, style)["change_pct"], rel=1e-9)
        assert interval["clusters"] == 2  # the small world's two scenes
    assert "95 % interval over 2 scenes" in markdown_table(result)


def test_refinement_interval_resamples_whole_scenes():
    # scene a: the refinement halves the error (two samples), b: no change, c: it doubles it
    paired = [("a", {"uniad": (1.0, 2.0), "vad": (1.0, 2.0)}), ("a", {"uniad": (1.0, 2.0), "vad": (1.0, 2.0)}),
              ("b", {"uniad": (3.0, 3.0), "vad": (3.0, 3.0)}), ("c", {"uniad": (2.0, 1.0), "vad": (2.0, 1.0)})]
    out = refinement_interval(paired, resamples=2000)
    vad = out["vad"]
    assert vad["change_pct"] == pytest.approx(100 * (7 - 8) / 8)
    assert (vad["final_l2_avg"], vad["prior_l2_avg"]) == (7 / 4, 8 / 4)
    assert (vad["clusters"], vad["clusters_better"]) == (3, 1)
    low, high = vad["ci95_pct"]
    assert -50.0 <= low < vad["change_pct"] < high <= 100.0  # all-a and all-c are the extremes
    assert refinement_interval(paired, resamples=2000) == out  # seeded
    # the same gain in every scene: no spread
    same = [(k, {"uniad": (1.0, 2.0), "vad": (3.0, 4.0)}) for k in "abcd"]
    assert refinement_interval(same)["vad"]["ci95_pct"] == pytest.approx([-25.0, -25.0])


def test_train_cli_runs_future_supervision_resumes_and_refuses_another_recipe(small_world, tmp_path):
    root, _ = small_world
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "resworld_cli", "train", "--data", str(root / "data"), "--out", str(out),
           "--steps", "3", "--batch-size", "2", "--future-supervision", "--log-every", "1",
           "--eval-every", "2", "--eval-samples", "3", "--threads", "2"]  # fmt: skip
    first = subprocess.run(cmd, check=True, capture_output=True, text=True)
    assert "step 3/3 (100.0 %)" in first.stdout and "eval step 2 on 3 samples" in first.stdout
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(log) == 3 and all(r["future"] > 0 for r in log)
    assert [json.loads(line)["step"] for line in (out / "eval_log.jsonl").read_text().splitlines()] == [2, 3]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["samples_seen"] == 6 and summary["finished"] is True
    run = json.loads((out / "run.json").read_text())
    assert run["model_config"]["flags"]["future_supervision"] is True
    assert (out / "curves.png").is_file() and (out / "eval.json").is_file()
    again = subprocess.run(cmd + ["--no-eval"], check=True, capture_output=True, text=True)
    assert f"resuming {out} at step 3/3" in again.stdout
    other = subprocess.run(cmd + ["--lr", "0.0005"], capture_output=True, text=True)
    assert other.returncode == 2 and "train_config.lr: 0.001 -> 0.0005" in other.stderr and "--fresh" in other.stderr


def test_eval_pools_datasets_with_one_interval_over_every_scene(small_world, tmp_path):
    """Several --data (held-out seeds): a result per dataset and one pooled over all their scenes."""
    root, _ = small_world
    twin = tmp_path / "twin"
    shutil.copytree(root / "data", twin)  # the same scenes under another name: pooled, they count twice
    out, md = tmp_path / "eval.json", tmp_path / "eval.md"
    cli = [sys.executable, "-m", "resworld_cli", "eval", "--model-dir", str(root / "onnx"), "--split", "all"]
    subprocess.run([*cli, "--data", str(root / "data"), "--data", str(twin), "--json", str(out), "--markdown", str(md)],
                   check=True, capture_output=True, text=True)
    result = json.loads(out.read_text())
    one, two = (result["groups"][str(d)] for d in (root / "data", twin))
    pooled = result["pooled"]
    assert one["rows"] == two["rows"] and pooled["samples"] == 2 * one["samples"]
    for a, b in zip(one["rows"], pooled["rows"]):
        assert a["l2"] == pytest.approx(b["l2"]) and a["collision"] == pytest.approx(b["collision"])
    for style in ("uniad", "vad"):
        assert pooled["refinement"][style]["clusters"] == 2 * one["refinement"][style]["clusters"]
        assert pooled["refinement"][style]["change_pct"] == pytest.approx(one["refinement"][style]["change_pct"])
    assert md.read_text().count("\n| ") >= 3 and "| pooled |" in md.read_text()
    # one dataset named twice is an error, not a double count
    twice = subprocess.run([*cli, "--data", str(twin), "--data", str(twin)], capture_output=True, text=True)
    assert twice.returncode == 2 and "names a dataset twice" in twice.stderr
