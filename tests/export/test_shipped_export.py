"""The shipped export (weights/tiny-export, what ``make serve`` serves) is the shipped weights, exported by this code.

Retrained weights or a changed graph without ``make ship-export`` fail here, not on a
user's machine.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from export.specs import offline_inputs
from model.config import get_config
from resworld_runtime.loader import load_model
from resworld_runtime.manifest import MANIFEST_NAME, Manifest, sha256_file
from resworld_runtime.offline import plan_offline

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "weights" / "tiny-export"
WEIGHTS = ROOT / "weights" / "tiny.safetensors"
STALE = "the shipped export is stale: run `make ship-export` and commit weights/tiny-export"
# fields a re-export may change without changing the model: measured parity, package versions, file hashes
VOLATILE = ("parity", "versions", "graphs")


@pytest.fixture(scope="module")
def fresh_export(tmp_path_factory) -> Path:
    """``make ship-export``'s command, into a temporary directory."""
    from resworld_cli import main

    out = tmp_path_factory.mktemp("fresh") / "tiny-export"
    assert main(["export", "--config", "tiny", "--checkpoint", str(WEIGHTS), "--out", str(out)]) == 0
    return out


def _manifest(model_dir: Path) -> dict:
    return json.loads((model_dir / MANIFEST_NAME).read_text())


def test_shipped_export_is_of_the_shipped_weights():
    manifest = Manifest.load(SHIPPED)
    assert manifest.trained, "the shipped export must be of trained weights"
    assert _manifest(SHIPPED)["weights_file_sha256"] == sha256_file(WEIGHTS), STALE
    for name, graph in manifest.graphs.items():
        assert sha256_file(SHIPPED / graph.file) == graph.sha256, f"{name}: {graph.file} differs from its manifest"


def test_shipped_export_equals_a_fresh_export(fresh_export):
    shipped, fresh = _manifest(SHIPPED), _manifest(fresh_export)
    for key in VOLATILE:
        shipped.pop(key), fresh.pop(key)
    assert shipped == fresh, STALE
    ours, theirs = Manifest.load(SHIPPED), Manifest.load(fresh_export)
    for name in ours.graphs:
        a, b = ours.graphs[name], theirs.graphs[name]
        assert (a.inputs, a.outputs) == (b.inputs, b.outputs), f"{name}: signature differs; {STALE}"
    # the same plans on the same frames (bit-identical files are the usual case, but a newer onnx may
    # serialise the same graph differently)
    cfg = get_config("tiny")
    inputs = offline_inputs(cfg, batch=2, rng=np.random.default_rng(7))
    plans = [plan_offline(load_model(d).run, ours.config, **inputs) for d in (SHIPPED, fresh_export)]
    for key in ("prior_trajectory", "final_trajectory"):
        assert np.abs(plans[0][key] - plans[1][key]).max() <= 1e-6, f"{key}: {STALE}"
        assert np.abs(plans[0][key]).max() > 0.1, "a model that plans nothing says nothing here"
