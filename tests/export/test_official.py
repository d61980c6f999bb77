"""The path a released checkpoint takes, on the official config (ResNet-50, 6 x 256 x 704, 256 x 100 x 100 BEV).

An authors'-format ``.pth`` of an official-size model is converted to our
safetensors, loaded strictly, and exported: three stage graphs, each checked
against PyTorch on fresh inputs, then k + 1 frames through the graphs against
``ResWorld.forward``. Part of the default suite; docs/export.md records its time.
"""

from __future__ import annotations

import time

import torch

from export.exporter import export_model
from resworld_runtime.manifest import sha256_file
from resworld_runtime.loader import load_model
from model.checkpoint import convert_authors_checkpoint, load_checkpoint, state_dict_sha256
from model.config import get_config
from model.network import ResWorld


def test_converted_official_checkpoint_exports_with_parity(tmp_path):
    cfg = get_config("official")
    torch.manual_seed(0)
    released = ResWorld(cfg).state_dict()
    src = tmp_path / "epoch_12_ema.pth"
    torch.save({"epoch": 12, "state_dict": released, "updates": 10560}, src)  # the MEGVII EMA container
    ckpt = tmp_path / "official.safetensors"
    assert convert_authors_checkpoint(src, ckpt, cfg).ok
    loaded_cfg, model = load_checkpoint(ckpt)
    # the converter may record the released input conventions; the network itself is the official one
    assert (loaded_cfg.name, loaded_cfg.image, loaded_cfg.bev, loaded_cfg.head) == (cfg.name, cfg.image, cfg.bev, cfg.head)

    out = tmp_path / "model"
    start = time.perf_counter()
    manifest = export_model(
        loaded_cfg, out, model=model, seed=0, weights_source=f"checkpoint {ckpt.name}", trained=True,
        weights_file_sha256=sha256_file(ckpt), log=None,
    )  # fmt: skip
    elapsed = time.perf_counter() - start
    sizes = {g.file: (out / g.file).stat().st_size for g in manifest.graphs.values()}
    print(f"official export: {elapsed:.0f} s; " + ", ".join(f"{k} {v / 2**20:.1f} MiB" for k, v in sizes.items()))

    assert manifest.model_name == "resworld-official" and manifest.temporal_mode == "project"
    assert manifest.state_dict_sha256 == state_dict_sha256(released)  # the released weights, unchanged
    assert manifest.weights_file_sha256 == sha256_file(ckpt)
    assert sum(sizes.values()) > 300 * 2**20  # ~80 M fp32 parameters, weights inside the files
    assert all(size < 2**31 for size in sizes.values())  # one protobuf each, no external data
    assert set(manifest.parity["graphs"]) == {"image_stage", "bev_stage", "head"}
    for name, errors in manifest.parity["graphs"].items():
        for output, err in errors.items():
            assert err["max_abs"] <= err["tolerance"], (name, output)
    assert manifest.parity["pipeline"]["final_trajectory"]["max_abs"] <= 1e-4
    load_model(out)
