"""The ONNX graphs behind ``resworld_runtime.device.DeviceArrays`` (one per operation and input count).

Separate from ``resworld_runtime.device`` because it needs the ``onnx`` package, which only the
``serve-gpu`` extra (and the training side) installs.
"""

from __future__ import annotations

try:
    from onnx import TensorProto, helper
except ImportError as exc:  # the CPU runtime image: io_binding is for device providers
    raise RuntimeError("io_binding needs the onnx package: pip install 'resworld-serve[serve-gpu]'") from exc

OPSET = 17
IR_VERSION = 8  # what every onnxruntime >= 1.14 reads


def graph(op: str, count: int) -> bytes:
    """The serialized ONNX model of one operation (float32 tensors of any shape)."""

    def tensor(name: str, elem: int = TensorProto.FLOAT, rank: int | None = None) -> object:
        shape = None if rank is None else [f"{name}_d{i}" for i in range(rank)]
        return helper.make_tensor_value_info(name, elem, shape)

    if op == "take":  # y = x[index] (a 0-d index does not survive the trip to an OrtValue: (1,) and Squeeze)
        axes = helper.make_tensor("axes", TensorProto.INT64, [1], [0])
        nodes = [
            helper.make_node("Constant", [], ["axes"], value=axes),
            helper.make_node("Gather", ["x", "index"], ["picked"], axis=0),
            helper.make_node("Squeeze", ["picked", "axes"], ["y"]),
        ]
        inputs = [tensor("x"), tensor("index", TensorProto.INT64, 1)]
        outputs = [tensor("y")]
    elif op == "stack":  # y = reshape(stack(x0..x{n-1}), shape)
        axes = helper.make_tensor("axes", TensorProto.INT64, [1], [0])
        nodes = [helper.make_node("Constant", [], ["axes"], value=axes)]
        nodes += [helper.make_node("Unsqueeze", [f"x{i}", "axes"], [f"u{i}"]) for i in range(count)]
        nodes += [
            helper.make_node("Concat", [f"u{i}" for i in range(count)], ["stacked"], axis=0),
            helper.make_node("Reshape", ["stacked", "shape"], ["y"]),
        ]
        inputs = [tensor(f"x{i}") for i in range(count)] + [tensor("shape", TensorProto.INT64, 1)]
        outputs = [tensor("y")]
    elif op == "reshape":
        nodes = [helper.make_node("Reshape", ["x", "shape"], ["y"])]
        inputs = [tensor("x"), tensor("shape", TensorProto.INT64, 1)]
        outputs = [tensor("y")]
    elif op == "finite":  # y[b] = sum(x[b] * 0): 0 when x[b] is finite, NaN otherwise
        zero = helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])
        flat = helper.make_tensor("flat", TensorProto.INT64, [2], [0, -1])
        one = helper.make_tensor("one", TensorProto.INT64, [1], [1])
        nodes = [
            helper.make_node("Constant", [], ["zero"], value=zero),
            helper.make_node("Constant", [], ["flat"], value=flat),
            helper.make_node("Constant", [], ["one"], value=one),
            helper.make_node("Reshape", ["x", "flat"], ["rows"]),
            helper.make_node("Mul", ["rows", "zero"], ["zeros"]),
            helper.make_node("ReduceSum", ["zeros", "one"], ["y"], keepdims=0),
        ]
        inputs = [tensor("x")]
        outputs = [tensor("y", rank=1)]
    else:
        raise ValueError(f"unknown device operation {op!r}")
    graph = helper.make_graph(nodes, f"resworld_{op}_{count}", inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION)
    return model.SerializeToString()
