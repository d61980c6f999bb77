"""FLOPs of an ONNX graph, counted from its nodes after shape inference.

Counted ops (one multiply-add = 2 FLOPs; biases, activations, normalisation and
sampling are not counted, as is usual for a roofline against matmul peak):

* ``Conv``: ``2 * prod(output) * prod(weight[1:])`` (``weight[1]`` is ``C_in / group``);
* ``ConvTranspose``: ``2 * prod(input) * prod(weight[1:])``;
* ``MatMul``: ``2 * prod(output) * K`` (numpy broadcasting);
* ``Gemm``: ``2 * M * N * K``;
* ``Einsum``: ``2 * prod(size of every index)`` for two operands (the loop nest),
  ``(n - 1)`` times that for ``n`` operands.

Shapes come from ``onnx.shape_inference`` (with data propagation) after fixing
every input's dynamic batch axis to ``batch``. A node whose shapes stay unknown is
listed in ``FlopCount.unknown`` rather than guessed.
"""

from __future__ import annotations

import copy
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import onnx
from onnx import shape_inference

COUNTED_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm", "Einsum")

Shape = tuple[int, ...]


@dataclass
class FlopCount:
    total: int = 0
    by_op: dict[str, int] = field(default_factory=dict)
    nodes: dict[str, int] = field(default_factory=dict)  # node name -> FLOPs (counted nodes only)
    node_counts: dict[str, int] = field(default_factory=dict)  # op type -> counted nodes
    unknown: list[str] = field(default_factory=list)  # counted-op nodes whose shapes are unknown

    def to_dict(self) -> dict:
        return {
            "total": self.total,
            "gflop": self.total / 1e9,
            "by_op": dict(self.by_op),
            "node_counts": dict(self.node_counts),
            "unknown": list(self.unknown),
        }


def fix_batch(model: onnx.ModelProto, batch: int = 1) -> onnx.ModelProto:
    """A copy with every graph input's symbolic first axis set to ``batch``."""
    fixed = copy.deepcopy(model)
    initializers = {i.name for i in fixed.graph.initializer}
    for value in fixed.graph.input:
        if value.name in initializers or not value.type.tensor_type.HasField("shape"):
            continue
        dims = value.type.tensor_type.shape.dim
        if dims and not dims[0].HasField("dim_value"):
            dims[0].ClearField("dim_param")
            dims[0].dim_value = batch
    return fixed


def inferred_shapes(model: onnx.ModelProto) -> dict[str, Shape | None]:
    """Every value's static shape after shape inference (None where any dim is unknown)."""
    inferred = shape_inference.infer_shapes(model, strict_mode=False, data_prop=True)
    shapes: dict[str, Shape | None] = {}
    for value in list(inferred.graph.input) + list(inferred.graph.value_info) + list(inferred.graph.output):
        t = value.type.tensor_type
        if not t.HasField("shape"):
            shapes[value.name] = None
            continue
        dims = [d.dim_value if d.HasField("dim_value") else None for d in t.shape.dim]
        shapes[value.name] = None if any(d is None for d in dims) else tuple(int(d) for d in dims)
    for init in inferred.graph.initializer:
        shapes[init.name] = tuple(int(d) for d in init.dims)
    return shapes


def _attr(node: onnx.NodeProto, name: str, default):
    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


def einsum_flops(equation: str, shapes: list[Shape]) -> int:
    """``2 * (n_operands - 1) * prod(index sizes)`` of an einsum (``...`` supported)."""
    lhs = equation.replace(" ", "").split("->")[0]
    terms = lhs.split(",")
    assert len(terms) == len(shapes), f"einsum {equation!r}: {len(terms)} terms for {len(shapes)} operands"
    sizes: dict[str, int] = {}
    for term, shape in zip(terms, shapes):
        if "..." in term:
            head, tail = term.split("...")
            ell = len(shape) - len(head) - len(tail)
            # ellipsis dims broadcast from the right: name them by their distance from its end
            letters = list(head) + [f"...{ell - i}" for i in range(ell)] + list(tail)
        else:
            letters = list(term)
        assert len(letters) == len(shape), f"einsum {equation!r}: term {term!r} vs shape {shape}"
        for letter, size in zip(letters, shape):
            sizes[letter] = max(sizes.get(letter, 1), int(size))
    loop = math.prod(sizes.values())
    return 2 * max(1, len(shapes) - 1) * loop


def node_flops(node: onnx.NodeProto, shapes: dict[str, Shape | None]) -> int | None:
    """FLOPs of one node (0 for ops that are not counted), None if its shapes are unknown."""
    op = node.op_type
    if op not in COUNTED_OPS:
        return 0

    def shape(i: int) -> Shape | None:
        return shapes.get(node.input[i]) if i < len(node.input) and node.input[i] else None

    out = shapes.get(node.output[0])
    if op == "Conv":
        w = shape(1)
        if out is None or w is None:
            return None
        return 2 * math.prod(out) * math.prod(w[1:])
    if op == "ConvTranspose":
        x, w = shape(0), shape(1)
        if x is None or w is None:
            return None
        return 2 * math.prod(x) * math.prod(w[1:])
    if op == "MatMul":
        a = shape(0)
        if out is None or a is None:
            return None
        k = a[-1]
        return 2 * math.prod(out) * k
    if op == "Gemm":
        a, b = shape(0), shape(1)
        if a is None or b is None:
            return None
        m, k = (a[1], a[0]) if _attr(node, "transA", 0) else (a[0], a[1])
        n = b[0] if _attr(node, "transB", 0) else b[1]
        return 2 * m * n * k
    if op == "Einsum":
        operand_shapes = [shapes.get(name) for name in node.input]
        if any(s is None for s in operand_shapes):
            return None
        equation = _attr(node, "equation", b"")
        equation = equation.decode() if isinstance(equation, bytes) else equation
        return einsum_flops(equation, operand_shapes)  # type: ignore[arg-type]
    return 0


def count_flops(model: onnx.ModelProto | str | Path, batch: int = 1) -> FlopCount:
    """FLOPs of the main graph with the batch axis fixed to ``batch``."""
    if not isinstance(model, onnx.ModelProto):
        model = onnx.load(str(model))
    fixed = fix_batch(model, batch)
    shapes = inferred_shapes(fixed)
    result = FlopCount()
    by_op: Counter[str] = Counter()
    counts: Counter[str] = Counter()
    for i, node in enumerate(fixed.graph.node):
        if node.op_type not in COUNTED_OPS:
            continue
        name = node.name or f"{node.op_type}_{i}"
        flops = node_flops(node, shapes)
        if flops is None:
            result.unknown.append(name)
            continue
        by_op[node.op_type] += flops
        counts[node.op_type] += 1
        result.nodes[name] = flops
    result.by_op = dict(by_op)
    result.node_counts = dict(counts)
    result.total = int(sum(by_op.values()))
    return result
