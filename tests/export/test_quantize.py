"""``resworld quantize``: an int8 copy of an export that loads, serves and states its cost."""

from __future__ import annotations

import json
import time

import numpy as np
import onnx
import pytest

from resworld_runtime.manifest import GRAPH_NAMES, Manifest, sha256_file
from export.quantize import QuantizeOptions, Recipe, quantize_model, render_dataset
from resworld_runtime.loader import RuntimeOptions, load_model

SMALL = QuantizeOptions(calibration_samples=2, held_out_samples=2, scenes=2, frames_per_scene=8, threads=1)


@pytest.fixture(scope="module")
def dataset(tiny_export, tmp_path_factory):
    m = tiny_export.manifest
    root = tmp_path_factory.mktemp("calib") / "synth"
    return render_dataset(root, m.image_height, m.image_width, SMALL.scenes, SMALL.frames_per_scene, SMALL.seed, lambda _: None)


@pytest.fixture(scope="module")
def int8_export(tiny_export, dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "tiny-int8"
    return out, quantize_model(tiny_export.model_dir, out, SMALL, dataset, log=lambda _: None)


def _ops(path) -> list[str]:
    return [n.op_type for n in onnx.load(str(path), load_external_data=False).graph.node]


def test_convolutions_of_the_chosen_graphs_become_int8(tiny_export, int8_export):
    out, manifest = int8_export
    assert manifest.precision == {"image_stage": "int8", "bev_stage": "int8", "head": "fp32"}
    for graph in ("image_stage", "bev_stage"):
        ops = _ops(out / manifest.graphs[graph].file)
        # QDQ: every Conv reads a dequantised weight, so there are at least as many DequantizeLinear as Conv
        assert ops.count("Conv") > 0 and ops.count("DequantizeLinear") >= ops.count("Conv")
        assert "QuantizeLinear" in ops
        assert manifest.graphs[graph].sha256 != tiny_export.manifest.graphs[graph].sha256
    head = manifest.graphs["head"]
    assert "QuantizeLinear" not in _ops(out / head.file)
    assert head.sha256 == tiny_export.manifest.graphs["head"].sha256 == sha256_file(out / head.file)


def test_the_new_manifest_verifies_and_records_recipe_and_cost(tiny_export, int8_export):
    out, manifest = int8_export
    loaded = Manifest.load(out, verify=True)  # every hash matches the files written
    assert loaded.precision == manifest.precision and loaded.model_hash != tiny_export.manifest.model_hash
    assert loaded.model_version == tiny_export.manifest.model_version + "+int8"
    q = loaded.quantization
    assert q["op_types"] == ["Conv"] and q["source_model_hash"] == tiny_export.manifest.model_hash
    assert q["quant_format"] == "qdq" and q["calibrate_method"] == "minmax" and "MinMax ranges" in q["recipe"]
    assert "2 samples of the train split" in q["calibration"]
    cost = loaded.parity["int8_vs_fp32"]
    assert cost["held_out_samples"] == 2
    assert 0.0 < cost["mean_waypoint_diff_m"] <= cost["max_waypoint_diff_m"] < 5.0  # int8 changed something, boundedly
    assert loaded.parity["graphs"] == tiny_export.manifest.parity["graphs"]  # the export's own parity is kept


def test_int8_plans_close_to_fp32_on_new_inputs(tiny_export, int8_export):
    from resworld_runtime.offline import plan_offline
    from tests.conftest import make_inputs

    out, _ = int8_export
    inputs = make_inputs(tiny_export.cfg, batch=1, seed=5)
    fp32 = load_model(tiny_export.model_dir, RuntimeOptions(intra_op_threads=1))
    int8 = load_model(out, RuntimeOptions(intra_op_threads=1))
    a = plan_offline(fp32.run, tiny_export.manifest.config, **inputs)["final_trajectory"]
    b = plan_offline(int8.run, tiny_export.manifest.config, **inputs)["final_trajectory"]
    assert a.shape == b.shape and np.isfinite(b).all()
    assert 0.0 < np.abs(a - b).max() < 1.0


def test_the_service_serves_and_reports_the_int8_model(int8_export):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    out, manifest = int8_export
    with TestClient(create_app(Settings(model_dir=out, intra_op_threads=1))) as client:
        deadline = time.monotonic() + 60
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "int8 model never turned ready"
            time.sleep(0.05)
        info = client.get("/v1/model").json()
    assert info["precision"] == manifest.precision and info["hash"] == manifest.model_hash


def test_refusals_name_the_problem(tiny_export, int8_export, dataset, tmp_path):
    out, _ = int8_export
    with pytest.raises(ValueError, match="already quantised"):
        quantize_model(out, tmp_path / "again", SMALL, dataset)
    with pytest.raises(ValueError, match="must differ"):
        quantize_model(tiny_export.model_dir, tiny_export.model_dir, SMALL, dataset)
    with pytest.raises(ValueError, match="graphs must be"):
        QuantizeOptions(graphs=("backbone",)).check()
    with pytest.raises(ValueError, match="no index.json"):
        quantize_model(tiny_export.model_dir, tmp_path / "x", SMALL, tmp_path)
    index = json.loads((dataset / "index.json").read_text())
    wrong = tmp_path / "wrong-size"
    wrong.mkdir()
    (wrong / "index.json").write_text(json.dumps({**index, "height": 64}))
    with pytest.raises(ValueError, match="the model takes 256x96"):
        quantize_model(tiny_export.model_dir, tmp_path / "y", SMALL, wrong)
    assert not (tmp_path / "y").exists() and not (tmp_path / "again").exists()


def test_cli_exit_codes(tiny_export, tmp_path):
    from resworld_cli import main

    assert main(["quantize", "--model-dir", str(tiny_export.model_dir), "--out", str(tmp_path / "o"), "--graphs", "nope"]) == 2
    assert main(["quantize", "--model-dir", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert set(GRAPH_NAMES) >= set(QuantizeOptions().graphs)


# --------------------------------------------------------------------------- recipes


@pytest.mark.parametrize(
    "recipe, field",
    [
        (Recipe(quant_format="int4"), "quant_format"),
        (Recipe(calibrate_method="mse"), "calibrate_method"),
        (Recipe(op_types=()), "op_types"),
    ],
)
def test_bad_recipes_are_refused_naming_the_field(recipe, field):
    with pytest.raises(ValueError, match=field):
        QuantizeOptions(recipe=recipe).check()


def test_recipe_round_trips_and_says_what_it_is():
    recipe = Recipe(quant_format="qoperator", calibrate_method="percentile", exclude_nodes=("node_conv2d",))
    assert Recipe.from_dict(recipe.to_dict()) == recipe
    assert Recipe.from_dict({}) == Recipe()
    assert "QOperator" in recipe.describe() and "percentile" in recipe.describe() and "1 nodes kept fp32" in recipe.describe()


def test_qoperator_writes_qlinearconv_and_excluded_nodes_stay_fp32(tiny_export, dataset, tmp_path):
    from export.quantize import quantize_graph, record_feeds, split_samples

    m = tiny_export.manifest
    calib, _ = split_samples(dataset, m, SMALL)
    fp32 = load_model(tiny_export.model_dir, RuntimeOptions(intra_op_threads=1))
    feeds = record_feeds(fp32.run, m.config, calib[:1])["bev_stage"]
    src = tiny_export.model_dir / m.graphs["bev_stage"].file
    convs = [n.name for n in onnx.load(str(src)).graph.node if n.op_type == "Conv"]
    dst = tmp_path / "bev_stage.onnx"
    quantize_graph(src, dst, feeds, Recipe(quant_format="qoperator", exclude_nodes=(convs[0],)))
    ops = _ops(dst)
    # every convolution but the excluded one became QLinearConv
    assert ops.count("QLinearConv") == len(convs) - 1 and ops.count("Conv") == 1
    assert "DequantizeLinear" in ops and "QuantizeLinear" in ops  # at the int8 region's borders
