"""``resworld ablation --jobs``: runs as parallel processes give the sequential table, keep a JSON
per run in ``--results``, report a failed run without stopping the others; ``--device cuda``
without CUDA is refused. A dry run of the GPU command on the CPU (about a minute on 2 cores)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from model.config import get_config
from resworld_data.world import RenderConfig, write_dataset

pytestmark = pytest.mark.timeout(180)  # a hang fails here instead of holding the suite
RUN_KEYS = {"variant", "seed", "command", "steps", "recipe", "model_config", "device", "wall_s", "row", "evaluation"}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two small synthetic scenes (one to train on, one to validate on)."""
    cfg = get_config("tiny")
    root = tmp_path_factory.mktemp("synth") / "data"
    write_dataset(root, num_scenes=2, seed=7, frames_per_scene=12, render=RenderConfig(height=cfg.image.height, width=cfg.image.width),
                  val_fraction=0.5)
    return root


def ablation(data, out, results, *extra: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "resworld_cli", "ablation", "--data", str(data), "--out", str(out), "--results", str(results),
               "--variants", "baseline,full", "--seeds", "0", "--steps", "1", "--batch-size", "2", "--threads", "1", *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=150)


def without_timing(table: dict) -> dict:
    """The table's numbers, less the minutes each run took."""
    rows = [{k: v for k, v in r.items() if k != "train_min"} for r in table["rows"]]
    variants = [{k: v for k, v in e.items() if k != "train_min"} for e in table["variants"]]
    return {"steps": table["steps"], "seeds": table["seeds"], "rows": rows, "variants": variants}


def test_parallel_runs_keep_a_json_each_and_give_the_sequential_table(data, tmp_path):
    parallel = ablation(data, tmp_path / "runs-par", tmp_path / "results-par", "--device", "cpu", "--jobs", "2")
    assert parallel.returncode == 0, parallel.stdout[-2000:] + parallel.stderr[-2000:]
    assert "2 runs, 2 at a time, 1 torch thread(s) each" in parallel.stdout
    results = tmp_path / "results-par"
    assert sorted(p.name for p in results.iterdir()) == ["ablation.json", "ablation.md", "baseline-s0.json", "full-s0.json"]
    for name, variant in (("baseline-s0", "baseline"), ("full-s0", "full")):
        record = json.loads((results / f"{name}.json").read_text())
        assert RUN_KEYS <= set(record) and (record["variant"], record["seed"], record["steps"]) == (variant, 0, 1)
        assert record["device"] == "cpu" and record["recipe"]["batch_size"] == 2 and record["wall_s"] > 0
        assert record["command"].startswith("resworld ablation ") and f"--variants {variant} " in record["command"]
        assert record["evaluation"]["samples"] == record["row"]["samples"] > 0
        # the checkpoints and the run's own log stay in the run directory
        run_dir = tmp_path / "runs-par" / name
        assert (run_dir / "ema.safetensors").is_file() and "step 1/1 (" in (run_dir / "ablation.log").read_text()

    sequential = ablation(data, tmp_path / "runs-seq", tmp_path / "results-seq", "--jobs", "1")
    assert sequential.returncode == 0, sequential.stdout[-2000:] + sequential.stderr[-2000:]
    par, seq = (json.loads((tmp_path / d / "ablation.json").read_text()) for d in ("results-par", "results-seq"))
    assert [(r["variant"], r["seed"]) for r in par["rows"]] == [("baseline", 0), ("full", 0)]
    assert without_timing(par) == without_timing(seq)
    minutes = re.compile(r"\| [\d.]+ \|$", re.M)  # the table's last column: training minutes
    md = [minutes.sub("|", (tmp_path / d / "ablation.md").read_text()) for d in ("results-par", "results-seq")]
    assert md[0] == md[1] and "| full |" in md[0]

    # a run that cannot start is reported with its log's end; the other run still gives its row
    (tmp_path / "runs-par" / "full-s0" / "last.pt").write_bytes(b"not a checkpoint")
    broken = ablation(data, tmp_path / "runs-par", tmp_path / "results-broken", "--jobs", "2")
    assert broken.returncode == 1
    assert "[full/s0] FAILED (exit 1)" in broken.stdout and "Error" in broken.stdout.split("FAILED")[1]
    table = json.loads((tmp_path / "results-broken" / "ablation.json").read_text())
    assert without_timing(table)["rows"] == without_timing(par)["rows"][:1]  # the complete run is only evaluated again
    assert [(f["variant"], f["seed"], f["returncode"]) for f in table["failed"]] == [("full", 0, 1)]
    assert any("Error" in line for line in table["failed"][0]["log_tail"])
    assert (tmp_path / "results-broken" / "baseline-s0.json").is_file() and not (tmp_path / "results-broken" / "full-s0.json").exists()
    assert "Failed, not in the table: full/s0 (exit 1)." in (tmp_path / "results-broken" / "ablation.md").read_text()


@pytest.mark.parametrize("command", ["ablation", "train"])
def test_cuda_without_cuda_is_refused(data, tmp_path, command):
    hidden = dict(os.environ, CUDA_VISIBLE_DEVICES="")  # no GPU visible, on a machine with one too
    done = subprocess.run([sys.executable, "-m", "resworld_cli", command, "--data", str(data), "--out", str(tmp_path / "run"),
                           "--device", "cuda", "--jobs" if command == "ablation" else "--steps", "2"],
                          capture_output=True, text=True, timeout=60, env=hidden)
    assert done.returncode == 2 and "CUDA" in done.stderr and "torch.cuda.is_available() is false" in done.stderr
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())  # nothing trained
