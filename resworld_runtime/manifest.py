"""The exported model's manifest: what the runtime needs to know, torch-free.

``manifest.json`` sits beside the three ONNX graphs. It names every graph's inputs
and outputs (symbolic batch axis ``"batch"``), the temporal mode and history spacing
the model was trained with, the camera rig order, image size and normalisation,
the coordinate conventions, the hashes of every file and of the weights, the parity
measured at export, and the tool versions used.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

MANIFEST_NAME = "manifest.json"
FORMAT_VERSION = 1
GRAPH_NAMES = ("image_stage", "bev_stage", "head")
# onnxruntime-extensions registers Python ops in this fixed domain (resworld_runtime/custom_ops.py)
CUSTOM_DOMAIN = "ai.onnx.contrib"

CONVENTIONS = {
    "ego_frame": "x forward, y left, z up, metres; poses are ego-to-global 4x4",
    "camera_frame": "OpenCV: x right, y down, z forward; cam_to_ego maps camera to ego",
    "planning_frame": "x right, y forward (nuScenes LIDAR_TOP axes), ego origin, metres",
    "trajectory": "per-step offsets in the planning frame, one step = step_s seconds",
    "bev_grid": "rows follow ego y (left) over y_range, columns ego x (forward) over x_range",
    "images": "uint8 RGB, layout (batch, camera, height, width, 3)",
    "frames": "history order [t, t-1, ..., t-k]",
    "commands": "0 right, 1 left, 2 straight",
}


CAN_BUS_ROTATION_TEXT = {
    "released": "can_bus[3:7] = [w, w, w, w]: the ego rotation quaternion's scalar part four times, logged sign (released pipeline)",
    "quaternion": "can_bus[3:7] = ego rotation quaternion (w, x, y, z), w >= 0",
}


def can_bus_rotation_of(config: dict[str, Any]) -> str:
    """The CAN-bus [3:7] convention a model config records; configs older than the field mean
    ``quaternion`` (what every model trained before it saw)."""
    rotation = config.get("can_bus_rotation", "quaternion")
    if rotation not in CAN_BUS_ROTATION_TEXT:
        raise ManifestError(f"config.can_bus_rotation must be one of {sorted(CAN_BUS_ROTATION_TEXT)}, got {rotation!r}")
    return rotation


def conventions_for(config: dict[str, Any]) -> dict[str, str]:
    """:data:`CONVENTIONS` plus the model's own CAN-bus conventions."""
    wrap = "wrapped into (-180, 180]" if config.get("can_bus_wrap_yaw", True) else "not wrapped (released)"
    return {**CONVENTIONS, "can_bus_rotation": CAN_BUS_ROTATION_TEXT[can_bus_rotation_of(config)], "can_bus_yaw_difference": f"degrees, {wrap}"}


class ManifestError(ValueError):
    """The model directory or its manifest is unusable."""


class HashMismatchError(ManifestError):
    """A file's sha256 differs from the one the manifest recorded."""


@dataclass
class TensorSpec:
    name: str
    dtype: str  # numpy dtype name: float32, int64, uint8
    shape: list[int | str]  # "batch" marks the dynamic batch axis

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TensorSpec":
        return cls(name=data["name"], dtype=data["dtype"], shape=list(data["shape"]))


@dataclass
class GraphSpec:
    file: str
    sha256: str
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "GraphSpec":
        return cls(
            file=data["file"],
            sha256=data["sha256"],
            inputs=[TensorSpec.from_dict(t) for t in data["inputs"]],
            outputs=[TensorSpec.from_dict(t) for t in data["outputs"]],
        )


@dataclass
class Manifest:
    """Everything the runtime reads about an exported model."""

    model_name: str
    model_version: str
    config: dict[str, Any]
    temporal_mode: str
    num_frames: int
    history_spacing_s: float
    history_tolerance_s: float
    step_s: float
    cameras: list[str]
    image_height: int
    image_width: int
    normalisation: dict[str, Any]
    graphs: dict[str, GraphSpec]
    opset: int
    deform_op: str
    # sha256 over the weights themselves (``model.checkpoint.state_dict_sha256``: every tensor's key,
    # dtype and bytes in sorted key order), whatever file or init they came from; always written by
    # the exporter, None only in a manifest from before the field when its origin hash was a file's
    state_dict_sha256: str | None
    weights_source: str
    trained: bool
    weights_file_sha256: str | None = None  # sha256 of the checkpoint file exported; None: no file (random init)
    custom_ops: dict[str, Any] | None = None
    parity: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    conventions: dict[str, str] = field(default_factory=lambda: dict(CONVENTIONS))
    exporter: str = "dynamo"  # torch.onnx exporter that wrote the graphs (added after format 1; optional)
    # graph name -> "fp32" | "int8" (``resworld quantize``); optional, fp32 everywhere when absent
    precision: dict[str, str] = field(default_factory=lambda: {name: "fp32" for name in GRAPH_NAMES})
    quantization: dict[str, Any] | None = None  # the int8 recipe and calibration data, when quantised
    # graph name -> {rewrite name: patterns replaced} (``export/rewrites.py``); empty: none applied (older exports)
    rewrites: dict[str, dict[str, int]] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    @property
    def can_bus_rotation(self) -> str:
        """``released`` or ``quaternion`` (``resworld.geometry.can_bus_row``); see :func:`can_bus_rotation_of`."""
        return can_bus_rotation_of(self.config)

    @property
    def can_bus_wrap_yaw(self) -> bool:
        """Whether the CAN-bus yaw difference is wrapped into (-180, 180] (configs older than the field: yes)."""
        return bool(self.config.get("can_bus_wrap_yaw", True))

    @property
    def bev_range(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The BEV grid's extent in the ego frame, metres: ((x_min, x_max), (y_min, y_max)).

        Configs without it are the tiny and official grids' (-30, 30) x (-15, 15).
        """
        bev = self.config.get("bev", {})
        x0, x1 = bev.get("x_range", (-30.0, 30.0))
        y0, y1 = bev.get("y_range", (-15.0, 15.0))
        return (float(x0), float(x1)), (float(y0), float(y1))

    @property
    def waypoint_steps(self) -> int:
        """Waypoints per trajectory: the head graph's step axis, else the config's ``head.fut_steps`` (6)."""
        for spec in self.graphs["head"].outputs:
            if spec.name == "final_trajectory" and isinstance(spec.shape[-2], int):
                return int(spec.shape[-2])
        return int(self.config.get("head", {}).get("fut_steps", 6))

    @property
    def waypoint_times_s(self) -> list[float]:
        """Seconds ahead of each waypoint: ``step_s``, ``2 step_s``, ..."""
        return [round(self.step_s * (i + 1), 6) for i in range(self.waypoint_steps)]

    @property
    def model_hash(self) -> str:
        """One short id for the whole export: hash over the graph hashes."""
        joined = "".join(self.graphs[name].sha256 for name in GRAPH_NAMES)
        return hashlib.sha256(joined.encode()).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def save(self, model_dir: str | Path) -> Path:
        path = Path(model_dir) / MANIFEST_NAME
        path.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")
        return path

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Manifest":
        if data.get("format_version") != FORMAT_VERSION:
            raise ManifestError(
                f"manifest format_version {data.get('format_version')!r} is not supported (expected {FORMAT_VERSION})"
            )
        try:
            graphs = {name: GraphSpec.from_dict(data["graphs"][name]) for name in GRAPH_NAMES}
            fields = _split_legacy_weights_hash({k: v for k, v in data.items() if k != "graphs"})
            manifest = cls(graphs=graphs, **fields)
        except (KeyError, TypeError) as exc:
            raise ManifestError(f"manifest is missing or has a malformed field: {exc}") from exc
        can_bus_rotation_of(manifest.config)  # an unknown convention fails at load, not per frame
        return manifest

    @classmethod
    def load(cls, model_dir: str | Path, verify: bool = True) -> "Manifest":
        """Read ``manifest.json``; with ``verify`` check every graph's sha256."""
        model_dir = Path(model_dir)
        path = model_dir / MANIFEST_NAME
        if not path.is_file():
            raise ManifestError(f"no {MANIFEST_NAME} in {model_dir}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ManifestError(f"{path} is not valid JSON: {exc}") from exc
        manifest = cls.from_dict(data)
        if verify:
            manifest.verify(model_dir)
        return manifest

    def verify(self, model_dir: str | Path) -> None:
        for name, graph in self.graphs.items():
            file = Path(model_dir) / graph.file
            if not file.is_file():
                raise ManifestError(f"graph {name!r}: file {graph.file} is missing")
            digest = sha256_file(file)
            if digest != graph.sha256:
                raise HashMismatchError(
                    f"graph {name!r}: {graph.file} has sha256 {digest[:12]}..., manifest says {graph.sha256[:12]}...; "
                    "the file was changed after export"
                )


def _split_legacy_weights_hash(fields: dict[str, Any]) -> dict[str, Any]:
    """Read the single ``weights_sha256`` of older manifests into the two fields that replace it.

    ``resworld export`` wrote the checkpoint file's sha256 there for a ``--checkpoint``
    export (``weights_source`` "checkpoint ...") and the state_dict hash for a random
    init. (The benchmarks' cached exports wrote the state_dict hash for checkpoints
    too; they compare ``state_dict_sha256``, find None and export again.)
    """
    if "weights_sha256" not in fields:
        return fields
    fields = dict(fields)
    legacy = fields.pop("weights_sha256")
    if str(fields.get("weights_source", "")).startswith("checkpoint "):
        fields.setdefault("weights_file_sha256", legacy)
        fields.setdefault("state_dict_sha256", None)
    else:
        fields.setdefault("state_dict_sha256", legacy)
    return fields


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()
