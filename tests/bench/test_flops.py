"""The FLOP counter against hand-computed counts on small graphs (``onnx.helper``)."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from bench.flops import count_flops, einsum_flops


def _model(nodes, inputs, outputs, initializers=()) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "g", inputs, outputs, initializer=list(initializers))
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def _weight(name: str, shape: tuple[int, ...]) -> onnx.TensorProto:
    return numpy_helper.from_array(np.zeros(shape, np.float32), name)


def _input(name: str, shape: list) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def _output(name: str) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, None)


def test_conv_with_dynamic_batch_fixed_to_one():
    # x (batch, 3, 8, 8) * w (4, 3, 3, 3), pad 1 -> (1, 4, 8, 8): every output element is 3*3*3 multiply-adds
    conv = helper.make_node("Conv", ["x", "w", "b"], ["y"], pads=[1, 1, 1, 1], kernel_shape=[3, 3])
    model = _model([conv], [_input("x", ["batch", 3, 8, 8])], [_output("y")], [_weight("w", (4, 3, 3, 3)), _weight("b", (4,))])
    count = count_flops(model, batch=1)
    assert count.total == 2 * (4 * 8 * 8) * (3 * 3 * 3) == 13824
    assert count.by_op == {"Conv": 13824}
    assert count.unknown == []
    assert count_flops(model, batch=3).total == 3 * 13824  # the batch multiplies


def test_strided_grouped_conv():
    # depthwise-style: 8 channels in 4 groups, stride 2, no padding: 16x16 -> 7x7, each output sums 2 x 3 x 3
    conv = helper.make_node("Conv", ["x", "w"], ["y"], kernel_shape=[3, 3], strides=[2, 2], group=4)
    model = _model([conv], [_input("x", [1, 8, 16, 16])], [_output("y")], [_weight("w", (8, 2, 3, 3))])
    assert count_flops(model).total == 2 * (8 * 7 * 7) * (2 * 3 * 3) == 14112


def test_conv_transpose():
    # every input element scatters into C_out/group x 3 x 3 outputs
    deconv = helper.make_node("ConvTranspose", ["x", "w"], ["y"], kernel_shape=[3, 3], strides=[2, 2])
    model = _model([deconv], [_input("x", [1, 4, 5, 5])], [_output("y")], [_weight("w", (4, 2, 3, 3))])
    assert count_flops(model).total == 2 * (4 * 5 * 5) * (2 * 3 * 3) == 3600


def test_matmul_broadcast_and_chain():
    # (batch, 5, 7) @ (7, 3) -> (1, 5, 3), then @ (3, 2) -> (1, 5, 2): shapes flow through inference
    m1 = helper.make_node("MatMul", ["a", "b"], ["c"])
    m2 = helper.make_node("MatMul", ["c", "d"], ["e"])
    relu = helper.make_node("Relu", ["e"], ["f"])  # not counted
    model = _model([m1, m2, relu], [_input("a", ["batch", 5, 7])], [_output("f")], [_weight("b", (7, 3)), _weight("d", (3, 2))])
    count = count_flops(model)
    assert count.total == 2 * 5 * 3 * 7 + 2 * 5 * 2 * 3 == 270
    assert count.node_counts == {"MatMul": 2}


def test_batched_matmul_of_two_inputs():
    mm = helper.make_node("MatMul", ["a", "b"], ["c"])
    model = _model([mm], [_input("a", [2, 4, 6, 8]), _input("b", [2, 4, 8, 3])], [_output("c")])
    assert count_flops(model).total == 2 * (2 * 4) * 6 * 3 * 8


def test_gemm_transposes():
    gemm = helper.make_node("Gemm", ["a", "w", "bias"], ["y"], transB=1)
    model = _model([gemm], [_input("a", [4, 6])], [_output("y")], [_weight("w", (5, 6)), _weight("bias", (5,))])
    assert count_flops(model).total == 2 * 4 * 5 * 6 == 240


def test_einsum_counts_the_loop_nest():
    # the image stage's frustum collapse: (m, k, h, w) x (m, c, h, w) -> (m, c, k, w)
    e = helper.make_node("Einsum", ["p", "x"], ["y"], equation="mkhw,mchw->mckw")
    model = _model([e], [_input("p", [2, 3, 4, 5]), _input("x", [2, 6, 4, 5])], [_output("y")])
    assert count_flops(model).total == 2 * (2 * 3 * 4 * 5 * 6) == 1440
    assert einsum_flops("...ij,...jk->...ik", [(7, 2, 3), (7, 3, 4)]) == 2 * 7 * 2 * 3 * 4


def test_unknown_shapes_are_listed_not_guessed():
    # a Reshape to a shape computed at runtime leaves the MatMul's input unknown
    reshape = helper.make_node("Reshape", ["x", "shape"], ["r"])
    mm = helper.make_node("MatMul", ["r", "w"], ["y"])
    model = _model(
        [reshape, mm],
        [_input("x", [1, 12]), helper.make_tensor_value_info("shape", TensorProto.INT64, [2])],
        [_output("y")],
        [_weight("w", (4, 2))],
    )
    count = count_flops(model)
    assert count.total == 0 and len(count.unknown) == 1


@pytest.mark.parametrize("equation", ["ij,jk->ik", "ij,jk"])
def test_einsum_without_or_with_implicit_output(equation):
    assert einsum_flops(equation, [(2, 3), (3, 4)]) == 2 * 2 * 3 * 4
