"""Exact graph rewrites applied after export: the same numbers from fewer or faster kernels.

Each rewrite replaces a node pattern that the exporter writes by one that
onnxruntime's CPU provider runs faster, computing the same values (the tests
check the rewritten graphs against the originals on real inputs, bit for bit
where the arithmetic is unchanged). They run on the saved ONNX model, before the
manifest hashes it, and the manifest's ``rewrites`` lists what was applied per
graph, so a reader of an export knows what its graphs are.

``einsum_to_matmul``  the image stage's lift ``einsum("mkhw,mchw->mckw")`` (depth
                      distribution x context features) as Transpose, MatMul,
                      Transpose: onnxruntime's Einsum kernel is slow for so few
                      FLOPs (its cost: docs/export.md); the MatMul form sums
                      over ``h`` in the same order (identical outputs).
``gather_channels``   Transpose (swap axes 0 and k), GatherND with constant indices
                      on axis 0, the same Transpose back (the exporter's RGB -> BGR
                      flip) as one Gather on axis k: two full-image copies fewer.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import onnx
from onnx import helper, numpy_helper

Rewrite = Callable[[onnx.ModelProto], int]  # rewrites the model in place -> how many patterns it replaced


def _consumers(graph: onnx.GraphProto) -> dict[str, list[onnx.NodeProto]]:
    out: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            out.setdefault(name, []).append(node)
    return out


def _producers(graph: onnx.GraphProto) -> dict[str, onnx.NodeProto]:
    return {name: node for node in graph.node for name in node.output}


def _attr(node: onnx.NodeProto, name: str, default=None):
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def _replace(graph: onnx.GraphProto, old: list[onnx.NodeProto], new: list[onnx.NodeProto]) -> None:
    """Put ``new`` where the first of ``old`` was (topological order holds: it consumes what ``old`` did)."""
    nodes = list(graph.node)
    at = min(nodes.index(n) for n in old)
    kept = [n for n in nodes if all(n is not o for o in old)]
    before = sum(1 for n in nodes[:at] if all(n is not o for o in old))
    del graph.node[:]
    graph.node.extend(kept[:before] + new + kept[before:])


def einsum_to_matmul(model: onnx.ModelProto) -> int:
    """``Einsum("mkhw,mchw->mckw", D, F)`` -> Transpose(F: m,w,c,h) @ Transpose(D: m,w,h,k) -> Transpose(m,c,k,w)."""
    graph = model.graph
    count = 0
    for node in list(graph.node):
        if node.op_type != "Einsum" or node.domain not in ("", "ai.onnx"):
            continue
        equation = _attr(node, "equation", b"")
        equation = (equation.decode() if isinstance(equation, bytes) else equation).replace(" ", "")
        if equation != "mkhw,mchw->mckw":
            continue
        depth, features = node.input
        out = node.output[0]
        new = [
            helper.make_node("Transpose", [depth], [f"{out}__depth_mwhk"], perm=[0, 3, 2, 1], name=f"{node.name}__depth_t"),
            helper.make_node("Transpose", [features], [f"{out}__feat_mwch"], perm=[0, 3, 1, 2], name=f"{node.name}__feat_t"),
            helper.make_node("MatMul", [f"{out}__feat_mwch", f"{out}__depth_mwhk"], [f"{out}__mwck"], name=f"{node.name}__matmul"),
            helper.make_node("Transpose", [f"{out}__mwck"], [out], perm=[0, 2, 3, 1], name=f"{node.name}__out_t"),
        ]
        _replace(graph, [node], new)
        count += 1
    return count


def gather_channels(model: onnx.ModelProto) -> int:
    """Transpose(swap 0, k) -> GatherND(constant (n, 1) indices, batch_dims 0) -> Transpose(swap 0, k) as Gather(axis k)."""
    graph = model.graph
    consumers = _consumers(graph)
    producers = _producers(graph)
    constants = {i.name: i for i in graph.initializer}
    outputs = {o.name for o in graph.output}
    count = 0
    for gnd in list(graph.node):
        if gnd.op_type != "GatherND" or _attr(gnd, "batch_dims", 0) != 0 or gnd.input[1] not in constants:
            continue
        first = producers.get(gnd.input[0])
        after = consumers.get(gnd.output[0], [])
        if first is None or first.op_type != "Transpose" or len(after) != 1 or after[0].op_type != "Transpose":
            continue
        second = after[0]
        perm = list(_attr(first, "perm", []))
        if perm != list(_attr(second, "perm", [])) or not perm:
            continue
        swapped = [i for i, p in enumerate(perm) if p != i]
        if len(swapped) != 2 or swapped[0] != 0:
            continue  # only a plain swap of axis 0 with one other axis undoes itself
        axis = swapped[1]
        indices = numpy_helper.to_array(constants[gnd.input[1]])
        if indices.ndim != 2 or indices.shape[1] != 1:
            continue
        if len(consumers.get(first.output[0], [])) != 1 or first.output[0] in outputs or gnd.output[0] in outputs:
            continue  # the intermediate tensors feed nothing else
        flat = f"{gnd.name}__indices"
        graph.initializer.append(numpy_helper.from_array(indices.reshape(-1).astype(np.int64), flat))
        new = [helper.make_node("Gather", [first.input[0], flat], [second.output[0]], axis=axis, name=f"{gnd.name}__gather")]
        _replace(graph, [first, gnd, second], new)
        count += 1
    if count:
        used = {name for node in graph.node for name in node.input}
        keep = [i for i in graph.initializer if i.name in used]
        del graph.initializer[:]
        graph.initializer.extend(keep)
    return count


REWRITES: dict[str, Rewrite] = {"einsum_to_matmul": einsum_to_matmul, "gather_channels": gather_channels}


def rewrite_model(model: onnx.ModelProto, names: tuple[str, ...] = tuple(REWRITES)) -> dict[str, int]:
    """Apply the named rewrites in order -> how many patterns each replaced (0: not found)."""
    unknown = [n for n in names if n not in REWRITES]
    if unknown:
        raise ValueError(f"rewrites: unknown {unknown}; choose from {list(REWRITES)}")
    applied = {name: REWRITES[name](model) for name in names}
    onnx.checker.check_model(model)
    return applied
