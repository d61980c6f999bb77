"""Typed checks of an exported graph: its signature, then its outputs against PyTorch.

Order (optimum's validator): the ONNX graph's inputs/outputs must match the spec
(names, dtypes, static dims, symbolic batch); every output must have the reference
shape; only then is the value error compared with the output's tolerance. Each
failure raises its own :class:`ExportError` subclass with a message naming the
graph and the output. numpy and onnx only (no torch).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from export.specs import BATCH, GraphExportSpec

_ONNX_DTYPES = {1: "float32", 2: "uint8", 7: "int64", 9: "bool", 10: "float16", 11: "float64", 6: "int32"}


class ExportError(RuntimeError):
    """The export could not produce a valid model directory."""


class GraphExportError(ExportError):
    """torch.onnx.export or onnx.checker failed on a graph."""


class GraphSignatureError(ExportError):
    """An ONNX graph's inputs or outputs differ from its spec."""


class ParityError(ExportError):
    """onnxruntime and PyTorch disagree on an exported graph."""


class ShapeMismatchError(ParityError):
    """An onnxruntime output has another shape than the PyTorch output."""


class ToleranceError(ParityError):
    """An onnxruntime output differs from PyTorch by more than its tolerance, or is not finite."""


def _value_info(value: Any) -> tuple[str, list[int | str]]:
    tensor = value.type.tensor_type
    dtype = _ONNX_DTYPES.get(tensor.elem_type, f"onnx-type-{tensor.elem_type}")
    dims: list[int | str] = []
    for dim in tensor.shape.dim:
        dims.append(dim.dim_param if dim.dim_param else int(dim.dim_value) if dim.HasField("dim_value") else "?")
    return dtype, dims


def check_signature(spec: GraphExportSpec, model: Any) -> None:
    """``model`` (onnx.ModelProto) has exactly the spec's inputs and outputs.

    Inputs must match in order, dtype and every dim (batch symbolic). Outputs must
    match in order and dtype; their dims must be the spec's where the graph states
    them (a custom node's output may carry no static shape).
    """
    graph = model.graph
    initializers = {i.name for i in graph.initializer}
    inputs = [v for v in graph.input if v.name not in initializers]
    got_in = [v.name for v in inputs]
    if got_in != spec.input_names:
        raise GraphSignatureError(f"{spec.name}: graph inputs {got_in}, spec says {spec.input_names}")
    for value, want in zip(inputs, spec.inputs):
        dtype, dims = _value_info(value)
        if dtype != want.dtype or dims != list(want.shape):
            raise GraphSignatureError(
                f"{spec.name}: input {want.name!r} is {dtype}{dims}, spec says {want.dtype}{list(want.shape)}"
            )
    got_out = [v.name for v in graph.output]
    if got_out != spec.output_names:
        raise GraphSignatureError(f"{spec.name}: graph outputs {got_out}, spec says {spec.output_names}")
    for value, want in zip(graph.output, spec.outputs):
        dtype, dims = _value_info(value)
        if dtype != want.dtype:
            raise GraphSignatureError(f"{spec.name}: output {want.name!r} is {dtype}, spec says {want.dtype}")
        if dims and (len(dims) != len(want.shape) or dims[0] != BATCH or any(
            isinstance(d, int) and d != s for d, s in zip(dims, want.shape)
        )):
            raise GraphSignatureError(
                f"{spec.name}: output {want.name!r} has dims {dims}, spec says {list(want.shape)}"
            )


def compare_outputs(
    spec: GraphExportSpec, batch: int, onnx_outputs: dict[str, np.ndarray], torch_outputs: dict[str, np.ndarray]
) -> dict[str, dict[str, float]]:
    """Per output: shape check, then ``max_abs``, ``max_rel`` and the tolerance.

    ``max_rel`` is ``max_abs / max|torch|`` (error relative to the output's scale;
    element-wise relative error is meaningless near zeros).

    Raises:
        ShapeMismatchError: an output's shape differs from PyTorch or from the spec.
        ToleranceError: an output is not finite or its ``max_abs`` exceeds its tolerance.
    """
    errors: dict[str, dict[str, float]] = {}
    for out in spec.outputs:
        got, ref = onnx_outputs[out.name], torch_outputs[out.name]
        want_shape = spec.concrete_shape(out.shape, batch)
        if got.shape != ref.shape or ref.shape != want_shape:
            raise ShapeMismatchError(
                f"{spec.name}.{out.name} (batch {batch}): onnxruntime shape {got.shape}, "
                f"PyTorch shape {ref.shape}, spec shape {want_shape}"
            )
        if not np.all(np.isfinite(got)) or not np.all(np.isfinite(ref)):
            raise ToleranceError(f"{spec.name}.{out.name} (batch {batch}): non-finite values")
        scale = float(np.abs(ref).max()) if ref.size else 0.0
        max_abs = float(np.abs(got.astype(np.float64) - ref.astype(np.float64)).max()) if ref.size else 0.0
        tolerance = out.tolerance(scale)
        errors[out.name] = {"max_abs": max_abs, "max_rel": max_abs / scale if scale else 0.0, "tolerance": tolerance}
        if max_abs > tolerance:
            raise ToleranceError(
                f"{spec.name}.{out.name} (batch {batch}): max abs error {max_abs:.3g} exceeds the tolerance "
                f"{tolerance:.3g} (atol {out.atol:g} + rtol {out.rtol:g} x max|ref| {scale:.3g})"
            )
    return errors


def merge_errors(runs: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Worst case over several batches, per output."""
    merged: dict[str, dict[str, float]] = {}
    for run in runs:
        for name, err in run.items():
            cur = merged.setdefault(name, dict(err))
            cur["max_abs"] = max(cur["max_abs"], err["max_abs"])
            cur["max_rel"] = max(cur["max_rel"], err["max_rel"])
            cur["tolerance"] = min(cur["tolerance"], err["tolerance"])
    return merged
