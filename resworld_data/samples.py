"""Training and evaluation samples from a synthetic dataset (``resworld synth``), numpy only.

Every frame of a split is decoded once and kept in memory; a sample is the tuple
of frame indices [t, t-0.5 s, t-1.0 s] (the current frame standing in for missing
history, as the released code does), assembled on access into the arrays
``ResWorld.forward`` and the loss take.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from resworld.geometry import can_bus_matrix, can_bus_row, check_can_bus_rotation


class SampleTable(Sequence):
    """Samples of one split of a :class:`resworld_data.world.SynthDataset`.

    Args:
        dataset: an opened ``SynthDataset``.
        split: ``"train"``, ``"val"`` or None for every scene.
        num_history: k (history frames per sample).
        require_future: keep only samples with all 6 future steps valid (the metric's rule).
        wrap_yaw: CAN-bus yaw-difference wrapping (the config's ``can_bus_wrap_yaw``).
        can_bus_rotation: what CAN-bus [3:7] holds (the config's ``can_bus_rotation``):
            ``quaternion`` or the released ``[w, w, w, w]``.
    """

    def __init__(
        self,
        dataset: Any,
        split: str | None,
        num_history: int = 2,
        require_future: bool = False,
        wrap_yaw: bool = True,
        can_bus_rotation: str = "quaternion",
    ):
        self.frames: list[Any] = []
        self.index: list[tuple[int, ...]] = []
        self.next_index: list[int] = []
        self.scene_of: list[str] = []  # per sample: its scene (the evaluation's bootstrap resamples scenes)
        self.wrap_yaw = wrap_yaw
        self.can_bus_rotation = check_can_bus_rotation(can_bus_rotation)
        scenes = dataset.split(split) if split else dataset.scene_ids
        for scene_id in scenes:
            base = len(self.frames)
            n = dataset.num_frames(scene_id)
            self.frames.extend(dataset.frame(scene_id, i) for i in range(n))
            for i in range(n):
                frame = self.frames[base + i]
                if require_future and not bool(np.all(frame.gt_future_valid)):
                    continue
                picks = dataset.history_indices(scene_id, i, num_history)
                self.index.append(tuple(base + j for j, _ in picks))
                self.scene_of.append(str(scene_id))
                # the frame one history step later (future supervision); itself at the scene end
                step = dataset.history_step
                self.next_index.append(base + i + step if i + step < n else base + i)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, Any]:
        frames = [self.frames[j] for j in self.index[i]]
        cur = frames[0]
        return {
            "images": np.stack([f.images for f in frames]),
            "intrinsics": np.stack([f.intrinsics for f in frames]).astype(np.float32),
            "cam_to_ego": np.stack([f.cam_to_ego for f in frames]).astype(np.float32),
            "post_rot": np.stack([f.post_rot for f in frames]).astype(np.float32),
            "post_tran": np.stack([f.post_tran for f in frames]).astype(np.float32),
            "ego_to_global": np.stack([f.ego_to_global for f in frames]),
            "can_bus": can_bus_matrix(self._can_bus_rows(frames), wrap_yaw=self.wrap_yaw),
            "command": np.int64(cur.command),
            "gt_future": cur.gt_future.astype(np.float32),
            "gt_valid": cur.gt_future_valid.astype(bool),
            "depth": cur.depth.astype(np.float32),
            "agent_boxes": cur.agent_boxes,
            "agent_valid": cur.agent_valid,
            "agent_class": cur.agent_class,
            "next_images": self.frames[self.next_index[i]].images,
            "next_ego_to_global": self.frames[self.next_index[i]].ego_to_global,
            "next_valid": np.bool_(self.next_index[i] != self.index[i][0]),
            "scene": self.scene_of[i],
        }

    def _can_bus_rows(self, frames: Sequence[Any]) -> np.ndarray:
        if self.can_bus_rotation == "quaternion":
            return np.stack([f.can_bus_row for f in frames])  # as the world stored them
        return np.stack([can_bus_row(f.ego_to_global, f.ego_status, self.can_bus_rotation) for f in frames])
