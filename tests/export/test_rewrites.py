"""``export/rewrites.py``: exact graph rewrites give the same outputs from other nodes, and the manifest says so."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.rewrites import REWRITES, einsum_to_matmul, gather_channels, rewrite_model


def _session(model: onnx.ModelProto) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def _ops(model: onnx.ModelProto) -> list[str]:
    return [n.op_type for n in model.graph.node]


def _lift_model() -> onnx.ModelProto:
    """The image stage's lift in isolation: (M, K, H, W) depth x (M, C, H, W) features."""
    graph = helper.make_graph(
        [helper.make_node("Einsum", ["d", "f"], ["y"], equation="mkhw,mchw->mckw", name="lift")],
        "lift",
        [helper.make_tensor_value_info("d", TensorProto.FLOAT, ["m", 5, 4, 7]),
         helper.make_tensor_value_info("f", TensorProto.FLOAT, ["m", 3, 4, 7])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["m", 3, 5, 7])],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def _flip_model(perm: list[int]) -> onnx.ModelProto:
    """Transpose -> GatherND (constant reversed indices on axis 0) -> the same Transpose: the exporter's RGB -> BGR."""
    indices = numpy_helper.from_array(np.array([[2], [1], [0]], np.int64), "idx")
    graph = helper.make_graph(
        [helper.make_node("Transpose", ["x"], ["t"], perm=perm, name="t1"),
         helper.make_node("GatherND", ["t", "idx"], ["g"], name="flip"),
         helper.make_node("Transpose", ["g"], ["y"], perm=perm, name="t2")],
        "flip",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 3, 4, 5])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        initializer=[indices],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def test_einsum_lift_becomes_one_matmul_with_identical_outputs():
    model = _lift_model()
    rng = np.random.default_rng(0)
    feeds = {"d": rng.standard_normal((6, 5, 4, 7), dtype=np.float32), "f": rng.standard_normal((6, 3, 4, 7), dtype=np.float32)}
    before = _session(model).run(None, feeds)[0]
    assert einsum_to_matmul(model) == 1
    assert _ops(model) == ["Transpose", "Transpose", "MatMul", "Transpose"]
    after = _session(model).run(None, feeds)[0]
    np.testing.assert_allclose(after, np.einsum("mkhw,mchw->mckw", feeds["d"], feeds["f"]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-6)


def test_other_einsums_are_left_alone():
    model = _lift_model()
    model.graph.node[0].attribute[0].s = b"bcs,bls->blc"
    assert einsum_to_matmul(model) == 0 and _ops(model) == ["Einsum"]


def test_channel_flip_becomes_one_gather_on_the_swapped_axis():
    model = _flip_model([1, 0, 2, 3])
    x = np.arange(2 * 3 * 4 * 5, dtype=np.float32).reshape(2, 3, 4, 5)
    before = _session(model).run(None, {"x": x})[0]
    assert gather_channels(model) == 1
    assert _ops(model) == ["Gather"] and [i.name for i in model.graph.initializer] == ["flip__indices"]
    after = _session(model).run(None, {"x": x})[0]
    assert np.array_equal(after, before) and np.array_equal(after, x[:, ::-1])


def test_a_transpose_that_is_not_a_swap_with_axis_zero_is_not_rewritten():
    model = _flip_model([1, 2, 0, 3])  # a rotation: the second Transpose does not undo the first
    assert gather_channels(model) == 0 and _ops(model) == ["Transpose", "GatherND", "Transpose"]


def test_unknown_rewrite_is_refused():
    with pytest.raises(ValueError, match="rewrites: unknown"):
        rewrite_model(_lift_model(), ("fuse_everything",))


def test_the_export_records_its_rewrites_and_its_image_stage_has_no_einsum(tiny_export):
    m = tiny_export.manifest
    assert set(m.rewrites) == {"image_stage", "bev_stage", "head"}
    assert all(set(r) == set(REWRITES) for r in m.rewrites.values())
    assert m.rewrites["image_stage"] == {"einsum_to_matmul": 1, "gather_channels": 1}
    image = onnx.load(str(tiny_export.model_dir / m.graphs["image_stage"].file))
    ops = _ops(image)
    assert "Einsum" not in ops and "GatherND" not in ops
