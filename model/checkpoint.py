"""Checkpoints: our safetensors files and the authors' ``.pth`` files.

Ours: a safetensors file of the state_dict with the config (JSON) in its metadata,
so a file alone rebuilds the model. Theirs: the MEGVII EMA container
``{'epoch', 'state_dict', 'updates'}`` (or mmcv's ``{'meta', 'state_dict',
'optimizer'}``), read with ``torch.load(weights_only=True)``: tensors and plain
containers only, never arbitrary pickled objects.

:func:`checkpoint_filter_fn` is the one place a foreign state_dict is converted:
unwrap, strip prefixes, rename by table, compare every key and shape.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from model.config import ResWorldConfig
from model.network import ResWorld

FORMAT = "resworld-serve/1"

# Prefixes stripped from every key: the DDP wrapper of a non-EMA training checkpoint.
STRIP_PREFIXES = ("module.",)
# (old prefix, new prefix) renames applied after stripping. Our module tree mirrors
# the released one key for key, so the table is empty; a layout change goes here.
RENAMES: tuple[tuple[str, str], ...] = ()


class CheckpointError(ValueError):
    """A checkpoint cannot be read or does not fit the model."""


@dataclass
class ConversionReport:
    """What did not line up between a foreign state_dict and the model."""

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    renamed: list[tuple[str, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def lines(self) -> list[str]:
        out = [f"renamed {a} -> {b}" for a, b in self.renamed]
        out += [f"missing    {k}" for k in self.missing]
        out += [f"unexpected {k}" for k in self.unexpected]
        out += [f"mis-shaped {k}: checkpoint {list(s)} vs model {list(d)}" for k, s, d in self.mismatched]
        return out


def _rename(key: str) -> str:
    for prefix in STRIP_PREFIXES:
        if key.startswith(prefix):
            key = key[len(prefix):]
    for old, new in RENAMES:
        if key.startswith(old):
            key = new + key[len(old):]
    return key


def compare_state_dict(state_dict: dict[str, torch.Tensor], model: torch.nn.Module) -> ConversionReport:
    """Every key of ``state_dict`` that ``model`` lacks, every model key it lacks, every shape that differs."""
    target = model.state_dict()
    report = ConversionReport()
    report.missing = [k for k in target if k not in state_dict]
    report.unexpected = [k for k in state_dict if k not in target]
    report.mismatched = [
        (k, tuple(v.shape), tuple(target[k].shape))
        for k, v in state_dict.items()
        if k in target and tuple(v.shape) != tuple(target[k].shape)
    ]
    return report


def checkpoint_filter_fn(
    state_dict: dict[str, torch.Tensor], model: torch.nn.Module
) -> tuple[dict[str, torch.Tensor], ConversionReport]:
    """Map a foreign state_dict onto ``model``'s keys; report every difference.

    Keys are renamed first, then compared with :func:`compare_state_dict`; an
    unexpected key is reported as the file spells it. The returned dict holds the
    tensors that fit, cast to the model's dtypes.
    """
    renamed: dict[str, torch.Tensor] = {}
    original: dict[str, str] = {}
    for key, value in state_dict.items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"entry {key!r} is a {type(value).__name__}, not a tensor")
        new = _rename(key)
        renamed[new] = value
        original[new] = key
    report = compare_state_dict(renamed, model)
    report.renamed = [(old, new) for new, old in original.items() if new != old]
    report.unexpected = [original[k] for k in report.unexpected]
    target = model.state_dict()
    rejected = {k for k, _, _ in report.mismatched}
    out = {k: v.to(target[k].dtype) for k, v in renamed.items() if k in target and k not in rejected}
    return out, report


def read_authors_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """The state_dict of an authors' ``.pth`` (EMA or mmcv container), safely unpickled."""
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError and friends
        raise CheckpointError(f"{path}: not a tensors-only checkpoint ({exc})") from exc
    if isinstance(obj, dict) and "state_dict" in obj:
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a dict with 'state_dict', got {type(obj).__name__}")
    return obj


def released_input_conventions(cfg: ResWorldConfig) -> ResWorldConfig:
    """``cfg`` with the input conventions a released checkpoint was trained on.

    CAN-bus [3:7] = [w, w, w, w] with the logged sign, yaw difference not wrapped
    (reference section 3.5). Everything else (sizes, flags) is the caller's config.
    """
    return cfg.replace(can_bus_rotation="released", can_bus_wrap_yaw=False)


def convert_authors_checkpoint(
    src: str | Path, dst: str | Path, cfg: ResWorldConfig, allow_partial: bool = False
) -> ConversionReport:
    """Convert an authors' checkpoint to ours; strict unless ``allow_partial``.

    The written config records the released pipeline's CAN-bus conventions whatever
    ``cfg`` says (:func:`released_input_conventions`): the weights were trained on them.
    """
    cfg = released_input_conventions(cfg)
    model = ResWorld(cfg)
    converted, report = checkpoint_filter_fn(read_authors_checkpoint(src), model)
    if not report.ok and not allow_partial:
        raise CheckpointError("checkpoint does not fit the model:\n  " + "\n  ".join(report.lines()))
    model.load_state_dict(converted, strict=not allow_partial)
    save_checkpoint(model, dst, source=f"converted from {Path(src).name}")
    return report


def state_dict_sha256(state_dict: dict[str, torch.Tensor]) -> str:
    """Hash of every tensor's bytes in key order (independent of the file format)."""
    digest = hashlib.sha256()
    for key in sorted(state_dict):
        tensor = state_dict[key].detach().cpu().contiguous()
        digest.update(key.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(tensor.numpy().tobytes() if tensor.dtype != torch.bfloat16 else tensor.view(torch.int16).numpy().tobytes())
    return digest.hexdigest()


def save_checkpoint(model: ResWorld, path: str | Path, **metadata: str) -> Path:
    """Write the state_dict as safetensors with the config embedded."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT, "config": model.cfg.to_json(), **{k: str(v) for k, v in metadata.items()}}
    save_file(tensors, str(path), metadata=meta)
    return path


def read_checkpoint(path: str | Path) -> tuple[ResWorldConfig, dict[str, torch.Tensor], dict[str, str]]:
    """Config, state_dict and metadata of one of our safetensors checkpoints."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata() or {}
            tensors = {k: handle.get_tensor(k) for k in handle.keys()}
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: not a safetensors file ({exc})") from exc
    if meta.get("format") != FORMAT or "config" not in meta:
        raise CheckpointError(f"{path}: no ResWorld config in the metadata (format {meta.get('format')!r})")
    return ResWorldConfig.from_json(meta["config"]), tensors, meta


class CheckpointMismatchError(CheckpointError):
    """A checkpoint's state_dict does not fit the model its config builds.

    ``report`` holds every missing, unexpected and mis-shaped key; the message
    lists them all, one per line.
    """

    def __init__(self, path: str | Path, report: ConversionReport):
        self.report = report
        super().__init__(f"{path}: state_dict does not fit the model:\n  " + "\n  ".join(report.lines()))


def load_checkpoint(path: str | Path) -> tuple[ResWorldConfig, ResWorld]:
    """Rebuild the model a checkpoint describes and load it strictly (eval mode).

    Raises:
        CheckpointError: the file is not one of our checkpoints.
        CheckpointMismatchError: its tensors do not fit the model (all differences listed).
    """
    cfg, tensors, _ = read_checkpoint(path)
    model = ResWorld(cfg)
    report = compare_state_dict(tensors, model)
    if not report.ok:
        raise CheckpointMismatchError(path, report)
    model.load_state_dict(tensors, strict=True)
    return cfg, model.eval()
