"""The official config (ResNet-50, 6 x 256 x 704, 256 x 100 x 100 BEV) exports and validates on a CPU box.

Slow tier (``make test-slow``): several minutes on 2 cores; docs/export.md records
the measured time and file sizes.
"""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.slow


def test_official_export(tmp_path):
    torch = pytest.importorskip("torch")
    from export.exporter import export_model
    from export.runtime import load_model
    from model.config import get_config

    torch.set_num_threads(2)
    start = time.perf_counter()
    manifest = export_model(get_config("official"), tmp_path, seed=0)
    elapsed = time.perf_counter() - start
    sizes = {g.file: (tmp_path / g.file).stat().st_size for g in manifest.graphs.values()}
    print(f"official export: {elapsed:.0f} s; " + ", ".join(f"{k} {v / 2**20:.1f} MiB" for k, v in sizes.items()))
    assert manifest.model_name == "resworld-official" and manifest.temporal_mode == "project"
    assert sum(sizes.values()) > 300 * 2**20  # ~80 M fp32 parameters, weights inside the files
    assert all(size < 2**31 for size in sizes.values())  # one protobuf each, no external data
    for name, errors in manifest.parity["graphs"].items():
        for out, err in errors.items():
            assert err["max_abs"] <= err["tolerance"], (name, out)
    assert manifest.parity["pipeline"]["final_trajectory"]["max_abs"] <= 1e-4
    load_model(tmp_path)
