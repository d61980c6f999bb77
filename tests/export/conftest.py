"""Session-scoped tiny exports, one per (temporal mode, deform op), made on first use.

Every export is a real ``export.exporter.export_model`` run of a seeded random-init
tiny model, including the exporter's own validation; the PyTorch model it came
from stays in memory as the reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest


@dataclass
class TinyExport:
    mode: str
    deform_op: str
    model_dir: Path
    cfg: Any  # model.config.ResWorldConfig
    model: Any  # model.network.ResWorld, eval mode, unpatched
    manifest: Any  # export.manifest.Manifest


@pytest.fixture(scope="session")
def export_tiny(tmp_path_factory):
    """``export_tiny(mode="warp", deform_op="gridsample") -> TinyExport``, cached per session."""
    torch = pytest.importorskip("torch")
    from export.exporter import export_model
    from model.config import get_config
    from model.network import ResWorld

    cache: dict[tuple[str, str], TinyExport] = {}

    def _export(mode: str = "warp", deform_op: str = "gridsample") -> TinyExport:
        key = (mode, deform_op)
        if key not in cache:
            cfg = get_config("tiny").replace(flags__temporal_mode=mode)
            torch.manual_seed(0)
            model = ResWorld(cfg).eval()
            out = tmp_path_factory.mktemp(f"tiny-{mode}-{deform_op}")
            manifest = export_model(cfg, out, model=model, seed=0, deform_op=deform_op, log=None)
            cache[key] = TinyExport(mode, deform_op, out, cfg, model, manifest)
        return cache[key]

    return _export


@pytest.fixture(scope="session")
def tiny_export(export_tiny) -> TinyExport:
    """The shipped default: tiny, warp mode, GridSample."""
    return export_tiny("warp", "gridsample")
