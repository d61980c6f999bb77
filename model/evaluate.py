"""Open-loop evaluation of a planner and two baselines on synthetic samples.

The planner is a PyTorch checkpoint (``.safetensors``) or an exported model
directory run through onnxruntime; both see the same samples and produce the
same JSON layout::

    {"rows": [{"method", "style", "l2": {"1s", "2s", "3s", "avg"},
               "collision": {"1s", "2s", "3s", "avg"}}, ...], "samples": N}

L2 in metres, collision in %. Baselines: constant velocity from the CAN bus
(current velocity held for 3 s) and stationary (all zeros).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model.metrics import MetricAccumulator, constant_velocity_offsets, cumulative, occupancy

INPUT_KEYS = ("images", "intrinsics", "cam_to_ego", "post_rot", "post_tran", "ego_to_global", "can_bus", "command")
# batch of numpy inputs -> final trajectories (B, modes, steps, 2), per-step offsets
Planner = Callable[[dict[str, np.ndarray]], np.ndarray]


def torch_planner(checkpoint: str | Path) -> tuple[Planner, dict[str, Any]]:
    import torch

    from model.checkpoint import load_checkpoint

    cfg, model = load_checkpoint(checkpoint)

    def plan(batch: dict[str, np.ndarray]) -> np.ndarray:
        with torch.no_grad():
            out = model(**{k: torch.from_numpy(np.ascontiguousarray(batch[k])) for k in INPUT_KEYS})
        return out.final_trajectory.numpy()

    return plan, cfg.to_dict()


def onnx_planner(model_dir: str | Path, threads: int = 0) -> tuple[Planner, dict[str, Any]]:
    from export.pipeline import plan_offline
    from export.runtime import RuntimeOptions, load_model

    runtime = load_model(model_dir, RuntimeOptions(intra_op_threads=threads))
    config = runtime.manifest.config

    def plan(batch: dict[str, np.ndarray]) -> np.ndarray:
        return plan_offline(runtime.run, config, **{k: batch[k] for k in INPUT_KEYS})["final_trajectory"]

    return plan, config


def load_planner(path: str | Path, threads: int = 0) -> tuple[Planner, dict[str, Any]]:
    """A checkpoint file -> PyTorch; a directory with manifest.json -> onnxruntime."""
    path = Path(path)
    if path.is_dir():
        return onnx_planner(path, threads)
    return torch_planner(path)


def stack(samples: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, np.ndarray]:
    return {k: np.stack([np.asarray(s[k]) for s in samples]) for k in keys}


def evaluate(planner: Planner | None, samples: Sequence[dict[str, Any]], batch_size: int = 4) -> dict[str, Any]:
    """Metrics of the planner (if any) and the baselines over samples with a full future."""
    accs = {"constant_velocity": MetricAccumulator(), "stationary": MetricAccumulator()}
    if planner is not None:
        accs = {"model": MetricAccumulator(), **accs}
    kept = [s for s in samples if bool(np.all(s["gt_valid"]))]
    for start in range(0, len(kept), batch_size):
        chunk = kept[start : start + batch_size]
        preds = planner(stack(chunk, INPUT_KEYS)) if planner is not None else None
        for j, sample in enumerate(chunk):
            gt = cumulative(sample["gt_future"])
            occ = occupancy(sample["agent_boxes"], sample["agent_valid"])
            if preds is not None:
                accs["model"].add(cumulative(preds[j, int(sample["command"])]), gt, occ)
            accs["constant_velocity"].add(cumulative(constant_velocity_offsets(sample["can_bus"][0])), gt, occ)
            accs["stationary"].add(np.zeros_like(gt), gt, occ)
    rows = [row for name, acc in accs.items() for row in acc.rows(name)]
    return {"rows": rows, "samples": len(kept)}


def markdown_table(result: dict[str, Any]) -> str:
    """Paper Table 1 style: one row per method and style."""
    lines = [
        "| method | metric style | L2 1s | L2 2s | L2 3s | L2 avg | CR 1s | CR 2s | CR 3s | CR avg |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        l2 = " | ".join(f"{row['l2'][k]:.3f}" for k in ("1s", "2s", "3s", "avg"))
        cr = " | ".join(f"{row['collision'][k]:.2f}" for k in ("1s", "2s", "3s", "avg"))
        lines.append(f"| {row['method']} | {row['style']} | {l2} | {cr} |")
    lines.append(f"\n{result['samples']} samples; L2 in m, collision rate (CR) in %.")
    return "\n".join(lines)
