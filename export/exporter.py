"""Export a ResWorld model to three ONNX stage graphs plus ``manifest.json``.

Generic over the declarative specs of ``export/specs.py``: for every graph, wrap
the PyTorch stage so that it returns exactly the spec's outputs, export it under
the deform-op patch (``export/patches.py``) with a dynamic batch axis, run
``onnx.checker``, check the graph's signature against the spec, then validate it
under onnxruntime against the *unpatched* PyTorch stage on fresh inputs (batch 1
and 3): shape first, then tolerance, typed errors (``export/validate.py``). A
last check runs the k + 1 frame plan through the three graphs against
``ResWorld.forward``. Only a model that passes every check gets its manifest.

Exporter: ``torch.onnx.export(..., dynamo=True)`` for opset >= 18 (the default);
the TorchScript exporter for opsets 14-17, which dynamo cannot write
(``docs/export.md`` compares the two on the tiny config and explains the choice).
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

import resworld
from export import patches, specs
from resworld_runtime import custom_ops
from resworld_runtime.manifest import GRAPH_NAMES, MANIFEST_NAME, GraphSpec, Manifest, TensorSpec, conventions_for, sha256_file
from export.specs import offline_inputs
from resworld_runtime.offline import plan_offline
from export.rewrites import REWRITES, rewrite_model
from export.validate import GraphExportError, ParityError, check_signature, compare_outputs, merge_errors
from model.checkpoint import state_dict_sha256
from model.config import ResWorldConfig
from model.network import ResWorld

EXPORTERS = ("dynamo", "torchscript")
DYNAMO_MIN_OPSET = 18  # torch 2.13's dynamo exporter has no lower implementations (docs/export.md)
DEFAULT_OPSET = 18
MAX_OPSET = 21  # onnxruntime >= 1.18 (the serve extra's floor) runs opset 21
VALIDATION_BATCHES = (1, 3)
TRACE_BATCH = 2  # torch.export specialises size-1 dims: trace with 2, run with any
MAX_BATCH = 4096


# ---------------------------------------------------------------- stage wrappers


class ImageStageGraph(nn.Module):
    """image stage -> ``frustum`` only (the depth probabilities are training-only)."""

    def __init__(self, model: ResWorld):
        super().__init__()
        self.stage = model.image_stage

    def forward(self, images, intrinsics, cam_to_ego, post_rot, post_tran):
        return self.stage(images, intrinsics, cam_to_ego, post_rot, post_tran).frustum


class BevStageGraph(nn.Module):
    def __init__(self, model: ResWorld):
        super().__init__()
        self.stage = model.bev_stage

    def forward(self, frustum, intrinsics, cam_to_target, post_rot, post_tran):
        return self.stage(frustum, intrinsics, cam_to_target, post_rot, post_tran).bev


class HeadGraph(nn.Module):
    """head -> the spec's outputs (trajectories; ``bev_future`` on request)."""

    def __init__(self, model: ResWorld, output_names: list[str]):
        super().__init__()
        self.head = model.head
        self.output_names = output_names

    def forward(self, bev, can_bus, command, frame_to_current=None):
        out = self.head(bev, can_bus, command, frame_to_current)
        return tuple(getattr(out, name) for name in self.output_names)


def stage_module(model: ResWorld, spec: specs.GraphExportSpec) -> nn.Module:
    if spec.name == "image_stage":
        return ImageStageGraph(model).eval()
    if spec.name == "bev_stage":
        return BevStageGraph(model).eval()
    return HeadGraph(model, spec.output_names).eval()


# ---------------------------------------------------------------- helpers


def _to_torch(feeds: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(np.ascontiguousarray(v)) for v in feeds.values())


def _outputs_dict(spec: specs.GraphExportSpec, out: Any) -> dict[str, np.ndarray]:
    out = out if isinstance(out, tuple) else (out,)
    return {name: t.detach().numpy() for name, t in zip(spec.output_names, out)}


def _session(path: Path, deform_op: str) -> ort.InferenceSession:
    so = ort.SessionOptions()
    if deform_op == "custom":
        custom_ops.register(so, custom_ops.manifest_entry())
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def _versions(deform_op: str) -> dict[str, str]:
    import onnxscript

    versions = {
        "resworld": resworld.__version__,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "onnxscript": onnxscript.__version__,
        "onnxruntime": ort.__version__,
        "numpy": np.__version__,
    }
    if deform_op == "custom":
        import onnxruntime_extensions

        versions["onnxruntime_extensions"] = onnxruntime_extensions.__version__
    return versions


# ---------------------------------------------------------------- one graph


def check_arguments(opset: int, deform_op: str, exporter: str = "auto") -> str:
    """Raise ValueError for an impossible combination; return the exporter to use."""
    if deform_op not in patches.DEFORM_OPS:
        raise ValueError(f"deform_op must be one of {patches.DEFORM_OPS}, got {deform_op!r}")
    if opset < patches.MIN_OPSET[deform_op]:
        hint = "; use deform-op 'decomposed' for older opsets" if deform_op != "decomposed" else ""
        raise ValueError(f"deform-op {deform_op!r} needs opset >= {patches.MIN_OPSET[deform_op]}, got {opset}{hint}")
    if opset > MAX_OPSET:
        raise ValueError(f"opset {opset} is newer than this onnx/onnxruntime pair supports (max {MAX_OPSET})")
    return resolve_exporter(exporter, opset)


def resolve_exporter(exporter: str, opset: int) -> str:
    """``auto``: dynamo where it can write the opset (>= 18), TorchScript below."""
    if exporter not in EXPORTERS + ("auto",):
        raise ValueError(f"exporter must be one of {EXPORTERS + ('auto',)}, got {exporter!r}")
    if exporter == "auto":
        return "dynamo" if opset >= DYNAMO_MIN_OPSET else "torchscript"
    if exporter == "dynamo" and opset < DYNAMO_MIN_OPSET:
        raise ValueError(
            f"the dynamo exporter writes opset >= {DYNAMO_MIN_OPSET} only (its down-conversion to {opset} fails); "
            "use exporter 'torchscript' or 'auto'"
        )
    return exporter


def export_graph(
    module: nn.Module,
    spec: specs.GraphExportSpec,
    path: Path,
    opset: int,
    deform_op: str,
    exporter: str = "dynamo",
    seed: int = 0,
    rewrites: tuple[str, ...] = (),
) -> tuple[onnx.ModelProto, dict[str, int]]:
    """Export ``module`` (already patched by the caller) to ``path`` per ``spec``, then apply the exact
    ``rewrites`` (``export/rewrites.py``); return the checked model and how many patterns each replaced."""
    feeds = spec.make_inputs(TRACE_BATCH, np.random.default_rng(seed))
    args = _to_torch(feeds)
    if deform_op == "custom":
        patches.register_onnx_schema()
    try:
        _run_exporter(module, args, spec, path, opset, deform_op, exporter)
    except Exception as exc:  # torch's exporters raise many untyped errors
        raise GraphExportError(f"{spec.name}: torch.onnx.export ({exporter}, opset {opset}) failed: {exc}") from exc
    model = onnx.load(str(path))
    changed = _strip_node_metadata(model)
    applied = rewrite_model(model, rewrites) if rewrites else {}
    if changed or any(applied.values()):
        onnx.save_model(model, str(path))
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise GraphExportError(f"{spec.name}: onnx.checker rejects {path.name}: {exc}") from exc
    check_signature(spec, model)
    return model, applied


def _run_exporter(module, args, spec, path, opset, deform_op, exporter) -> None:
    with torch.no_grad(), _known_warnings_filtered():
        if exporter == "dynamo":
            batch = torch.export.Dim(specs.BATCH, min=1, max=MAX_BATCH)
            dynamic = {name: {0: batch} for name in spec.input_names}
            program = torch.onnx.export(
                module,
                args,
                dynamo=True,
                input_names=spec.input_names,
                output_names=spec.output_names,
                opset_version=opset,
                dynamic_shapes=dynamic,
                custom_translation_table=patches.onnx_translation_table() if deform_op == "custom" else None,
                optimize=True,
                verbose=False,
            )
            program.save(str(path), external_data=False)
        elif exporter == "torchscript":
            if deform_op == "custom":
                patches.register_torchscript_symbolic(opset)
            axes = {name: {0: specs.BATCH} for name in spec.input_names + spec.output_names}
            torch.onnx.export(
                module,
                args,
                str(path),
                dynamo=False,
                input_names=spec.input_names,
                output_names=spec.output_names,
                opset_version=opset,
                dynamic_axes=axes,
            )
        else:
            raise ValueError(f"exporter must be one of {EXPORTERS}, got {exporter!r}")


def _strip_node_metadata(model: onnx.ModelProto) -> bool:
    """Drop dynamo's per-node debug metadata (stack traces with absolute source paths).

    They make the file, and so its sha256, depend on where the checkout lives and
    enlarge it (docs/export.md); nothing at runtime reads them.
    """
    stripped = False
    for node in model.graph.node:
        if len(node.metadata_props):
            del node.metadata_props[:]
            stripped = True
    return stripped


# Messages the exporters emit that docs/export.md ("Warnings") explains; anything else is shown.
_KNOWN_WARNINGS: tuple[tuple[str, type[Warning]], ...] = (
    # dynamo: every input's axis 0 is the one Dim "batch"; torch notes that it renames the shared
    # symbol once (the graph's axis is named "batch" everywhere, check_signature verifies it)
    (r"# The axis name: batch will not be used, since it shares the same shape constraints", UserWarning),
    # torch.export internals: pytree's LeafSpec deprecation, raised inside torch while copying specs
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning),
    # TorchScript path: the exporter itself is deprecated, and torch calls a deprecated helper of its own
    (r"You are using the legacy TorchScript-based ONNX export", DeprecationWarning),
    (r"The feature will be removed\. Please remove usage of this function", DeprecationWarning),
    # TorchScript path: constants the tracer bakes in are static by the spec (BEV grid size, the bda
    # identity, the sampling image size); the batch axis never passes through them
    (r"torch\.tensor results are registered as constants in the trace", torch.jit.TracerWarning),
    (r"Converting a tensor to a Python (float|integer|boolean)", torch.jit.TracerWarning),
    # TorchScript path: command indexing; commands are 0..2 (never negative) by the contract
    (r"Exporting aten::index operator of advanced indexing", UserWarning),
)
# Loggers whose warnings are informational for this model (docs/export.md explains each).
_QUIET_LOGGERS = (
    "torch.onnx._internal.exporter._registration",  # "torchvision is not installed. Skipping torchvision::nms"
    "onnxscript.optimizer._constant_folding",  # "Skipping constant folding for op Split with multiple outputs"
)


@contextlib.contextmanager
def _known_warnings_filtered():
    saved = {name: logging.getLogger(name).level for name in _QUIET_LOGGERS}
    with warnings.catch_warnings():
        for message, category in _KNOWN_WARNINGS:
            warnings.filterwarnings("ignore", message=message, category=category)
        for name in _QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.ERROR)
        try:
            yield
        finally:
            for name, level in saved.items():
                logging.getLogger(name).setLevel(level)


def validate_graph(
    module: nn.Module,
    spec: specs.GraphExportSpec,
    path: Path,
    deform_op: str,
    seed: int,
    batches: tuple[int, ...] = VALIDATION_BATCHES,
) -> dict[str, dict[str, float]]:
    """onnxruntime vs PyTorch on fresh inputs per batch size -> worst error per output."""
    session = _session(path, deform_op)
    runs = []
    for i, batch in enumerate(batches):
        feeds = spec.make_inputs(batch, np.random.default_rng([seed, 1000 + i]))
        with torch.no_grad():
            ref = _outputs_dict(spec, module(*_to_torch(feeds)))
        got = dict(zip(spec.output_names, session.run(spec.output_names, feeds)))
        runs.append(compare_outputs(spec, batch, got, ref))
    return merge_errors(runs)


def validate_pipeline(model: ResWorld, out_dir: Path, files: dict[str, str], deform_op: str, seed: int, batch: int = 1):
    """k + 1 frames through the three graphs vs ``ResWorld.forward`` -> error per trajectory."""
    sessions = {name: _session(out_dir / files[name], deform_op) for name in GRAPH_NAMES}

    def run(graph: str, **feeds: np.ndarray) -> dict[str, np.ndarray]:
        names = [o.name for o in sessions[graph].get_outputs()]
        return dict(zip(names, sessions[graph].run(names, feeds)))

    inputs = offline_inputs(model.cfg, batch, np.random.default_rng([seed, 2000]))
    got = plan_offline(run, model.cfg.to_dict(), **inputs)
    with torch.no_grad():
        ref = model(*(torch.from_numpy(np.ascontiguousarray(v)) for v in inputs.values()))
    errors = {}
    for name in ("prior_trajectory", "final_trajectory"):
        r = getattr(ref, name).numpy()
        max_abs = float(np.abs(got[name].astype(np.float64) - r).max())
        errors[name] = {"max_abs": max_abs, "max_rel": max_abs / float(np.abs(r).max()), "tolerance": specs.TRAJECTORY_ATOL}
        if got[name].shape != r.shape or max_abs > specs.TRAJECTORY_ATOL:
            raise ParityError(
                f"pipeline.{name}: the three graphs give max abs error {max_abs:.3g} against ResWorld.forward "
                f"(tolerance {specs.TRAJECTORY_ATOL:g})"
            )
    return errors


# ---------------------------------------------------------------- the model


def export_model(
    cfg: ResWorldConfig,
    out_dir: str | Path,
    model: ResWorld | None = None,
    seed: int = 0,
    opset: int = DEFAULT_OPSET,
    deform_op: str = "gridsample",
    weights_source: str = "random-init seed 0",
    trained: bool = False,
    weights_file_sha256: str | None = None,
    *,
    with_bev_future: bool = False,
    exporter: str = "auto",
    model_version: str | None = None,
    rewrites: tuple[str, ...] = tuple(REWRITES),
    validate: bool = True,
    log: Callable[[str], None] | None = print,
) -> Manifest:
    """Export ``model`` (or a seeded random-init ``ResWorld(cfg)``) to ``out_dir``.

    Args:
        cfg: network config; ``cfg.flags.temporal_mode`` decides the head's inputs.
        out_dir: created if missing; gets ``image_stage.onnx``, ``bev_stage.onnx``,
            ``head.onnx`` and, once every check passed, ``manifest.json``.
        model: the network to export (eval mode is set); None builds ``ResWorld(cfg)``
            after ``torch.manual_seed(seed)``.
        seed: random init seed; also seeds the validation inputs.
        opset: default-domain opset (``gridsample``/``custom`` need >= 16).
        deform_op: ``gridsample`` | ``custom`` | ``decomposed`` (``export/patches.py``).
        weights_source, trained: recorded in the manifest.
        weights_file_sha256: sha256 of the checkpoint file the model was loaded from (None:
            no file, e.g. a random init). The manifest's ``state_dict_sha256`` is always
            computed here (``model.checkpoint.state_dict_sha256``).
        with_bev_future: also output ``bev_future`` from the head.
        exporter: ``auto`` (dynamo for opset >= 18, TorchScript below), ``dynamo``
            or ``torchscript``; the manifest records the one used.
        model_version: defaults to ``<package version>+<weights hash[:12]>``.
        rewrites: exact graph rewrites applied after export (``export/rewrites.py``; all by
            default); the validation below checks the rewritten graphs, and the manifest's
            ``rewrites`` records what each graph got.
        validate: run the onnxruntime-vs-PyTorch checks (always on from the CLI); off,
            the manifest's parity says ``{"validated": false}``.
        log: progress lines (None: quiet).

    Raises:
        ValueError: bad ``deform_op``/``opset``/``exporter``.
        GraphExportError, GraphSignatureError, ShapeMismatchError, ParityError
            (``export.validate.ExportError``): the export is invalid (the directory
            then has no manifest).
    """
    say = log or (lambda _msg: None)
    exporter = check_arguments(opset, deform_op, exporter)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / MANIFEST_NAME).unlink(missing_ok=True)  # a failed re-export must not leave a stale manifest

    if model is None:
        torch.manual_seed(seed)
        model = ResWorld(cfg)
    elif model.cfg != cfg:
        raise ValueError("model.cfg differs from cfg; pass the config the model was built with")
    model.eval()
    weights_hash = state_dict_sha256(model.state_dict())
    graph_specs = specs.graph_specs(cfg, with_bev_future)

    graphs: dict[str, GraphSpec] = {}
    parity: dict[str, Any] = {"validated": validate}
    if validate:
        parity.update(batches=list(VALIDATION_BATCHES), graphs={})
    files = {name: f"{name}.onnx" for name in GRAPH_NAMES}
    applied: dict[str, dict[str, int]] = {}
    for name in GRAPH_NAMES:
        spec, path = graph_specs[name], out_dir / files[name]
        module = stage_module(model, spec)
        start = time.perf_counter()
        with patches.export_patches(deform_op):
            _, applied[name] = export_graph(module, spec, path, opset, deform_op, exporter, seed, rewrites)
        say(f"{name}: exported with {exporter} opset {opset} deform-op {deform_op} in {time.perf_counter() - start:.1f} s "
            f"({path.stat().st_size / 2**20:.1f} MiB)")
        if validate:
            errors = validate_graph(module, spec, path, deform_op, seed)  # unpatched: the true model
            parity["graphs"][name] = errors
            for out, err in errors.items():
                say(f"  {name}.{out}: max abs {err['max_abs']:.3g}, max rel {err['max_rel']:.3g} "
                    f"(tolerance {err['tolerance']:.3g}) over batches {list(VALIDATION_BATCHES)}")
        graphs[name] = GraphSpec(
            file=files[name],
            sha256=sha256_file(path),
            inputs=[TensorSpec(i.name, i.dtype, list(i.shape)) for i in spec.inputs],
            outputs=[TensorSpec(o.name, o.dtype, list(o.shape)) for o in spec.outputs],
        )
    if validate:
        parity["pipeline"] = validate_pipeline(model, out_dir, files, deform_op, seed)
        for out, err in parity["pipeline"].items():
            say(f"  pipeline.{out} (k+1 frames vs ResWorld.forward): max abs {err['max_abs']:.3g}")

    ic = cfg.image
    manifest = Manifest(
        model_name=f"resworld-{cfg.name}",
        model_version=model_version or f"{resworld.__version__}+{weights_hash[:12]}",
        config=json.loads(cfg.to_json()),
        temporal_mode=cfg.flags.temporal_mode,
        num_frames=cfg.num_frames,
        history_spacing_s=cfg.history_spacing_s,
        history_tolerance_s=cfg.history_tolerance_s,
        step_s=cfg.step_s,
        cameras=list(ic.camera_order),
        image_height=ic.height,
        image_width=ic.width,
        normalisation={"mean": list(ic.mean), "std": list(ic.std), "bgr": ic.bgr, "input": "uint8 RGB, normalised in the graph"},
        graphs=graphs,
        opset=opset,
        deform_op=deform_op,
        state_dict_sha256=weights_hash,
        weights_file_sha256=weights_file_sha256,
        weights_source=weights_source,
        trained=trained,
        custom_ops=custom_ops.manifest_entry() if deform_op == "custom" else None,
        parity=parity,
        versions=_versions(deform_op),
        exporter=exporter,
        conventions=conventions_for(cfg.to_dict()),
        rewrites=applied,
    )
    manifest.save(out_dir)
    say(f"wrote {out_dir / MANIFEST_NAME} (model {manifest.model_name} {manifest.model_version}, hash {manifest.model_hash})")
    return manifest
