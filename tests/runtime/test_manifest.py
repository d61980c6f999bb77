"""The manifest: every field filled, round trip, hash refusal, custom ops only through the helper."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnxruntime as ort
import pytest

from export import specs
from resworld_runtime import custom_ops
from resworld_runtime.manifest import GRAPH_NAMES, MANIFEST_NAME, HashMismatchError, Manifest, ManifestError, sha256_file
from resworld_runtime.loader import RuntimeOptions, load_model
from model.checkpoint import state_dict_sha256
from model.config import ResWorldConfig


def test_every_field_is_filled(tiny_export):
    m, cfg = tiny_export.manifest, tiny_export.cfg
    assert m.model_name == "resworld-tiny" and m.model_version.endswith(m.state_dict_sha256[:12])
    assert ResWorldConfig.from_dict(m.config) == cfg and m.config == json.loads(cfg.to_json())
    assert m.config["flags"]["temporal_mode"] == m.temporal_mode == "warp"
    assert (m.num_frames, m.history_spacing_s, m.history_tolerance_s, m.step_s) == (3, 0.5, 0.15, 0.5)
    assert m.cameras == list(cfg.image.camera_order) and (m.image_height, m.image_width) == (96, 256)
    assert m.normalisation["mean"] == list(cfg.image.mean) and m.normalisation["bgr"] is True
    assert set(m.conventions) >= {"ego_frame", "planning_frame", "trajectory", "frames", "commands"}
    assert (m.opset, m.deform_op, m.exporter, m.custom_ops) == (18, "gridsample", "dynamo", None)
    assert m.state_dict_sha256 == state_dict_sha256(tiny_export.model.state_dict())
    assert m.weights_file_sha256 is None  # a random init has no file
    assert m.weights_source == "random-init seed 0" and m.trained is False
    assert set(m.versions) >= {"torch", "onnx", "onnxruntime", "onnxscript"}
    for name, spec in specs.graph_specs(cfg).items():
        graph = m.graphs[name]
        assert graph.sha256 == sha256_file(tiny_export.model_dir / graph.file)
        assert [(t.name, t.dtype, t.shape) for t in graph.inputs] == [(t.name, t.dtype, list(t.shape)) for t in spec.inputs]
        assert [(t.name, t.dtype, t.shape) for t in graph.outputs] == [(t.name, t.dtype, list(t.shape)) for t in spec.outputs]
        assert set(m.parity["graphs"][name]) == set(spec.output_names)


def test_round_trip(tiny_export):
    on_disk = json.loads((tiny_export.model_dir / MANIFEST_NAME).read_text())
    loaded = Manifest.load(tiny_export.model_dir)
    assert loaded.to_dict() == on_disk == tiny_export.manifest.to_dict()
    assert Manifest.from_dict(loaded.to_dict()) == loaded
    assert loaded.model_hash == tiny_export.manifest.model_hash


def test_a_manifest_without_newer_fields_still_loads(tiny_export):
    data = tiny_export.manifest.to_dict()
    del data["exporter"]  # manifests written before the field existed
    assert Manifest.from_dict(data).exporter == "dynamo"


@pytest.mark.parametrize(
    "source,state_dict_hash,file_hash",
    [("random-init seed 0", "legacy", None), ("checkpoint tiny.safetensors", None, "legacy")],
)
def test_a_manifest_with_the_single_weights_hash_still_loads(tiny_export, source, state_dict_hash, file_hash):
    """Before the split, ``weights_sha256`` held the file hash for checkpoint exports, the state_dict hash otherwise."""
    data = tiny_export.manifest.to_dict()
    del data["state_dict_sha256"], data["weights_file_sha256"]
    data.update(weights_sha256="legacy", weights_source=source)
    loaded = Manifest.from_dict(data)
    assert (loaded.state_dict_sha256, loaded.weights_file_sha256) == (state_dict_hash, file_hash)
    assert "weights_sha256" not in loaded.to_dict()


@pytest.fixture
def copied(tiny_export, tmp_path):
    target = tmp_path / "model"
    shutil.copytree(tiny_export.model_dir, target)
    return target


def test_a_tampered_graph_is_refused(copied):
    path = copied / "bev_stage.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit inside the weights
    path.write_bytes(bytes(data))
    with pytest.raises(HashMismatchError, match="bev_stage"):
        Manifest.load(copied)
    with pytest.raises(HashMismatchError, match="changed after export"):
        load_model(copied)


def test_a_missing_graph_or_manifest_is_refused(copied, tmp_path):
    (copied / "head.onnx").unlink()
    with pytest.raises(ManifestError, match="missing"):
        load_model(copied)
    with pytest.raises(ManifestError, match="no manifest.json"):
        load_model(tmp_path / "nowhere")


def test_custom_op_graph_loads_only_through_the_registering_helper(export_tiny):
    exp = export_tiny("warp", "custom")
    assert exp.manifest.custom_ops == {
        "domain": "ai.onnx.contrib", "ops": ["ResWorldDeformAttn"], "provider": "onnxruntime-extensions"
    }
    assert "onnxruntime_extensions" in exp.manifest.versions
    with pytest.raises(Exception, match="ResWorldDeformAttn"):
        ort.InferenceSession(str(exp.model_dir / "head.onnx"), providers=["CPUExecutionProvider"])
    for name in ("image_stage", "bev_stage"):  # only the head holds the custom node
        ort.InferenceSession(str(exp.model_dir / f"{name}.onnx"), providers=["CPUExecutionProvider"])
    runtime = load_model(exp.model_dir, RuntimeOptions(intra_op_threads=1))
    feeds = specs.head_spec(exp.cfg).make_inputs(2, np.random.default_rng(0))
    assert runtime.run("head", **feeds)["final_trajectory"].shape == (2, 3, 6, 2)


def test_unknown_custom_ops_are_refused():
    so = ort.SessionOptions()
    entry = custom_ops.manifest_entry()
    for bad in ({**entry, "provider": "tensorrt-plugins"}, {**entry, "domain": "ai.other"}, {**entry, "ops": ["Nope"]}):
        with pytest.raises(custom_ops.CustomOpError):
            custom_ops.register(so, bad)
    assert issubclass(custom_ops.CustomOpError, ManifestError)


def test_graph_names_are_the_manifest_keys(tiny_export):
    assert tuple(tiny_export.manifest.graphs) == GRAPH_NAMES
    assert sorted(p.name for p in tiny_export.model_dir.iterdir()) == sorted([MANIFEST_NAME] + [f"{g}.onnx" for g in GRAPH_NAMES])


def test_session_options_turn_spinning_off_unless_asked():
    from resworld_runtime.loader import session_options

    def spin(options):
        so = session_options(options)
        return [so.get_session_config_entry(f"session.{pool}.allow_spinning") for pool in ("intra_op", "inter_op")]

    assert spin(RuntimeOptions()) == ["0", "0"]
    assert spin(RuntimeOptions(allow_spinning=True)) == ["1", "1"]
    overridden = RuntimeOptions(extra_session_config={"session.intra_op.allow_spinning": "1"})
    assert spin(overridden) == ["1", "0"]  # an explicit entry wins over the field
