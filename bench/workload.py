"""The two ways of planning one frame, for any graph runner (onnxruntime or PyTorch).

* **stateful** (the service, ``service/engine.py``): the new frame's image stage; then
  ``warp``: its bev stage, and the head over its BEV plus the k cached BEVs;
  ``project``: the bev stage for all k + 1 frames in one batch (the new frustum plus
  the k cached ones, each with its own calibration, into the current ego frame),
  and the head.
* **stateless** (the released code at test time): all k + 1 frames through the image
  and bev stages, then the head (``resworld_runtime.offline.plan_offline``).

A :class:`FrameWorkload` holds one sample of k + 1 realistic frames
(``export.specs.offline_inputs``) and the cached history features the stateful
path reads; both are computed once, before anything is timed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from export.specs import offline_inputs
from resworld_runtime.offline import frame_geometry, plan_offline

from bench.models import RunGraph


@dataclass
class FrameWorkload:
    mode: str  # warp | project
    config: dict[str, Any]  # cfg.to_dict()
    inputs: dict[str, np.ndarray]  # offline inputs, batch 1, frames [t, t-1, ...]
    geometry: dict[str, np.ndarray]  # frame_geometry of the sample: cam_to_target (T, N, 4, 4), ...
    cached: list[dict[str, np.ndarray]]  # per history frame: warp {"bev"}, project {"frustum"} (batch 1)

    @property
    def num_frames(self) -> int:
        return int(self.inputs["images"].shape[1])

    def image_feeds(self, f: int) -> dict[str, np.ndarray]:
        x, g = self.inputs, self.geometry
        return {
            "images": x["images"][:, f],
            "intrinsics": x["intrinsics"][:, f],
            "cam_to_ego": g["camera_vector_cam_to_ego"][f][None],
            "post_rot": x["post_rot"][:, f],
            "post_tran": x["post_tran"][:, f],
        }

    def bev_feeds(self, f: int, frustum: np.ndarray) -> dict[str, np.ndarray]:
        x = self.inputs
        return {
            "frustum": frustum,
            "intrinsics": x["intrinsics"][:, f],
            "cam_to_target": self.geometry["cam_to_target"][f][None],
            "post_rot": x["post_rot"][:, f],
            "post_tran": x["post_tran"][:, f],
        }

    def head_feeds(self, bevs: np.ndarray) -> dict[str, np.ndarray]:
        feeds = {"bev": bevs, "can_bus": self.inputs["can_bus"], "command": self.inputs["command"]}
        if self.mode == "warp":
            feeds["frame_to_current"] = self.geometry["frame_to_current"][None]
        return feeds


def build_workload(cfg: Any, run: RunGraph, seed: int = 0) -> FrameWorkload:
    """One sample of k + 1 frames and its history features, computed with ``run``."""
    inputs = offline_inputs(cfg, 1, np.random.default_rng([seed, 7]))
    config = cfg.to_dict()
    geometry = frame_geometry(config, inputs["ego_to_global"][0], inputs["cam_to_ego"][0])
    work = FrameWorkload(cfg.flags.temporal_mode, config, inputs, geometry, [])
    for f in range(1, work.num_frames):
        frustum = run("image_stage", **work.image_feeds(f))["frustum"]
        if work.mode == "warp":
            work.cached.append({"bev": run("bev_stage", **work.bev_feeds(f, frustum))["bev"]})
        else:
            work.cached.append({"frustum": frustum})
    return work


def _bev_call(work: FrameWorkload, frustum: np.ndarray) -> dict[str, np.ndarray]:
    """The bev stage's feeds for a new frame: warp the new frame alone, project all k + 1 frames."""
    if work.mode == "warp":
        return work.bev_feeds(0, frustum)
    x = work.inputs
    return {
        "frustum": np.concatenate([frustum] + [c["frustum"] for c in work.cached]),  # (T, N, C, D, Wf)
        "intrinsics": x["intrinsics"][0],
        "cam_to_target": work.geometry["cam_to_target"],  # every frame into the current ego frame
        "post_rot": x["post_rot"][0],
        "post_tran": x["post_tran"][0],
    }


def _head_bevs(work: FrameWorkload, bev: np.ndarray) -> np.ndarray:
    """The bev stage's output as the head's (1, T, E, Hb, Wb), history from the cache in warp mode."""
    if work.mode == "warp":
        return np.stack([bev] + [c["bev"] for c in work.cached], axis=1)
    return bev.reshape(1, work.num_frames, *bev.shape[1:])


def stateful_step(run: RunGraph, work: FrameWorkload) -> dict[str, np.ndarray]:
    """The service's per-frame work with the history cached: new frame only, then the head."""
    frustum = run("image_stage", **work.image_feeds(0))["frustum"]  # (1, N, C, D, Wf)
    bev = run("bev_stage", **_bev_call(work, frustum))["bev"]
    return run("head", **work.head_feeds(_head_bevs(work, bev)))


def stateless_step(run: RunGraph, work: FrameWorkload) -> dict[str, np.ndarray]:
    """All k + 1 frames recomputed (the released test-time behaviour)."""
    return plan_offline(run, work.config, **work.inputs)


def stage_feeds(work: FrameWorkload, run: RunGraph) -> dict[str, dict[str, np.ndarray]]:
    """The exact feeds the stateful step gives each graph (for per-stage timing)."""
    image = work.image_feeds(0)
    bev_call = _bev_call(work, run("image_stage", **image)["frustum"])
    head = work.head_feeds(_head_bevs(work, run("bev_stage", **bev_call)["bev"]))
    return {"image_stage": image, "bev_stage": bev_call, "head": head}
