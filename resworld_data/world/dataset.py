"""On-disk synthetic datasets: a deterministic writer and a reader (``SynthDataset``).

Layout (``docs/synthetic-world.md`` has the full description)::

    DIR/index.json                  format, seeds, configs, cameras, scenes, train/val split
    DIR/scene-0000/scene.json       per-frame metadata: index, tick, timestamp, command, image paths
    DIR/scene-0000/arrays.npz       per-frame arrays (poses, CAN bus, futures, agent boxes) + calibration
    DIR/scene-0000/depth.npz        one (N, H, W) float16 depth map per frame (key "000000", ...)
    DIR/scene-0000/CAM_FRONT/000000.png   (or .jpg) one RGB image per camera per frame

Writing twice with the same arguments gives byte-identical files: JSON is written with
sorted keys, zip members of the ``.npz`` files carry a fixed timestamp, and PNG/JPEG
encoding has no time-dependent metadata.

A training sample is the current frame plus ``k`` history frames 0.5 s apart; where the
scene has no such history the current frame stands in, as in the released code.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from resworld.geometry import can_bus_matrix, can_bus_row, cameras_to_current

from .config import KEYFRAME_INTERVAL_S, TICK_RATE_HZ, RenderConfig, WorldConfig, ticks_per_frame
from .scene import Frame, Scene, scene_occurrences

FORMAT = "resworld-synth"
FORMAT_VERSION = 1
IMAGE_EXTENSIONS = {"png": ".png", "jpeg": ".jpg"}
DEFAULT_DURATION_S = 20.0  # nuScenes scenes are ~20 s


class DatasetFormatError(ValueError):
    """The directory is not a dataset this reader understands."""


def default_frames_per_scene(rate: str) -> int:
    """Frames in a 20 s scene at ``rate`` (40 keyframes, or 240 frames at 12 Hz)."""
    return int(round(DEFAULT_DURATION_S * TICK_RATE_HZ / ticks_per_frame(rate)))


class NpzWriter:
    """Incremental ``numpy.savez_compressed`` with fixed zip timestamps, so that the
    bytes depend on the data only (numpy's own writer stamps the current time)."""

    def __init__(self, path: Path) -> None:
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED)

    def add(self, name: str, value: np.ndarray) -> None:
        info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
        info.compress_type = zipfile.ZIP_DEFLATED
        info.external_attr = 0o644 << 16
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.ascontiguousarray(value), allow_pickle=False)
        self._zip.writestr(info, buf.getvalue())

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> "NpzWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` as a deterministic ``.npz`` (see ``NpzWriter``)."""
    with NpzWriter(path) as w:
        for name, value in arrays.items():
            w.add(name, value)


def _write_json(path: Path, obj: dict) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


def _encode_image(image: np.ndarray, image_format: str, jpeg_quality: int) -> bytes:
    from PIL import Image  # only the dataset needs an image codec

    buf = io.BytesIO()
    if image_format == "png":
        Image.fromarray(image).save(buf, format="PNG", compress_level=6)
    else:
        Image.fromarray(image).save(buf, format="JPEG", quality=jpeg_quality, subsampling=0)
    return buf.getvalue()


def scene_split(num_scenes: int, val_fraction: float) -> list[str]:
    """Split per scene index: the last ``round(num_scenes * val_fraction)`` scenes are val."""
    num_val = int(round(num_scenes * val_fraction))
    if num_scenes >= 2 and val_fraction > 0:
        num_val = min(max(num_val, 1), num_scenes - 1)
    else:
        num_val = 0
    return ["train"] * (num_scenes - num_val) + ["val"] * num_val


def write_dataset(
    out_dir: str | Path,
    num_scenes: int,
    seed: int,
    frames_per_scene: int | None = None,
    rate: str = "keyframe",
    render: RenderConfig | None = None,
    world: WorldConfig | None = None,
    image_format: str = "png",
    jpeg_quality: int = 92,
    val_fraction: float = 0.2,
    write_depth: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Generate ``num_scenes`` scenes and write them under ``out_dir``; returns the index.

    Scene ``i`` is ``Scene.generate(seed=(seed, i))``, so one scene can be regenerated
    without the others.
    """
    if image_format not in IMAGE_EXTENSIONS:
        raise ValueError(f"image_format must be one of {sorted(IMAGE_EXTENSIONS)}, got {image_format!r}")
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    render = render or RenderConfig()
    world = world or WorldConfig()
    step = ticks_per_frame(rate)
    frames_per_scene = frames_per_scene or default_frames_per_scene(rate)
    if frames_per_scene < 1:
        raise ValueError(f"frames_per_scene must be >= 1, got {frames_per_scene}")
    duration_s = (frames_per_scene - 1) * step / TICK_RATE_HZ
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    ext = IMAGE_EXTENSIONS[image_format]
    splits = scene_split(num_scenes, val_fraction)

    from .event_report import EventShares, scene_shares  # the report reads scenes; scenes need no report

    scenes = []
    camera_names: tuple[str, ...] = ()
    shares = EventShares()
    for i in range(num_scenes):
        scene_id = f"scene-{i:04d}"
        scene = Scene.generate((seed, i), world, duration_s, scene_id=scene_id)
        sdir = root / scene_id
        sdir.mkdir(parents=True, exist_ok=True)
        frames_meta, per_frame = [], []
        depth = NpzWriter(sdir / "depth.npz") if write_depth else None
        for frame in scene.frames(rate, render):
            camera_names = frame.camera_names
            paths = []
            for name, image in zip(frame.camera_names, frame.images):
                rel = f"{name}/{frame.index:06d}{ext}"
                (sdir / name).mkdir(parents=True, exist_ok=True)
                (sdir / rel).write_bytes(_encode_image(image, image_format, jpeg_quality))
                paths.append(rel)
            frames_meta.append({"index": frame.index, "tick": frame.tick, "timestamp": frame.timestamp,
                                "is_keyframe": frame.is_keyframe, "command": frame.command, "images": paths,
                                "num_agents": int(len(frame.agent_ids))})
            if depth is not None:
                depth.add(f"{frame.index:06d}", frame.depth.astype(np.float16))
            # keep the ground truth, drop the pixels: a scene's images need not fit in memory
            per_frame.append(replace(frame, images=np.empty(0, np.uint8), depth=np.empty(0, np.float32)))
        if depth is not None:
            depth.close()
        save_npz(sdir / "arrays.npz", _stack_frames(per_frame))
        scene_meta = {
            "scene_id": scene_id, "seed": [seed, i], "split": splits[i], "rate": rate,
            "frame_interval_s": step / TICK_RATE_HZ, "camera_names": list(camera_names), "frames": frames_meta,
        }
        if scene.events is not None:
            shares.add(scene_shares(scene, rate))
            scene_meta["events"] = [{"kind": o.name, "agent_id": o.agent, "first_tick": o.first_tick,
                                     "last_tick": o.last_tick} for o in scene_occurrences(scene)]
        _write_json(sdir / "scene.json", scene_meta)
        scenes.append({"scene_id": scene_id, "dir": scene_id, "seed": [seed, i], "split": splits[i],
                       "num_frames": len(frames_meta)})
        if progress is not None:
            progress(f"{scene_id}: {len(frames_meta)} frames ({splits[i]})")

    world_config = asdict(world)
    if not world.events.enabled:
        del world_config["events"]  # a world without events is described as it always was
    index = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "seed": seed,
        "scene_seed_rule": "Scene.generate(seed=(seed, scene_index), config=world_config, duration_s=duration_s)",
        "duration_s": duration_s,
        "num_scenes": num_scenes,
        "rate": rate,
        "frame_interval_s": step / TICK_RATE_HZ,
        "keyframe_interval_s": KEYFRAME_INTERVAL_S,
        "frames_per_scene": frames_per_scene,
        "height": render.height,
        "width": render.width,
        "image_format": image_format,
        "jpeg_quality": jpeg_quality if image_format == "jpeg" else None,
        "has_depth": write_depth,
        "depth": "float16 metres along camera z, 0 = sky",
        "camera_names": list(camera_names),
        "world_config": world_config,
        "render_config": asdict(render),
        "val_fraction": val_fraction,
        "splits": {name: [s["scene_id"] for s in scenes if s["split"] == name] for name in ("train", "val")},
        "scenes": scenes,
    }
    if world.events.enabled:
        index["event_shares"] = shares.shares()  # event_report.py's counts over these scenes
    _write_json(root / "index.json", index)
    return index


def _stack_frames(frames: list[Frame]) -> dict[str, np.ndarray]:
    """Per-scene arrays; agent arrays padded to the scene's largest agent count."""
    a_max = max(len(f.agent_ids) for f in frames)
    num = len(frames)
    boxes = np.zeros((num, 6, a_max, 5))
    valid = np.zeros((num, 6, a_max), dtype=bool)
    now = np.zeros((num, a_max, 5))
    velocity = np.zeros((num, a_max, 2))
    cls = np.full((num, a_max), -1, dtype=np.int8)
    ids = np.full((num, a_max), -1, dtype=np.int32)
    for i, f in enumerate(frames):
        a = len(f.agent_ids)
        boxes[i, :, :a], valid[i, :, :a], now[i, :a] = f.agent_boxes, f.agent_valid, f.agent_boxes_now
        cls[i, :a], ids[i, :a], velocity[i, :a] = f.agent_class, f.agent_ids, f.agent_velocity
    first = frames[0]
    return {
        "index": np.array([f.index for f in frames], dtype=np.int64),
        "tick": np.array([f.tick for f in frames], dtype=np.int64),
        "timestamp": np.array([f.timestamp for f in frames], dtype=np.float64),
        "is_keyframe": np.array([f.is_keyframe for f in frames], dtype=bool),
        "command": np.array([f.command for f in frames], dtype=np.int64),
        "ego_to_global": np.stack([f.ego_to_global for f in frames]),
        "ego_status": np.stack([f.ego_status for f in frames]),
        "can_bus_row": np.stack([f.can_bus_row for f in frames]),
        "gt_future": np.stack([f.gt_future for f in frames]),
        "gt_future_valid": np.stack([f.gt_future_valid for f in frames]),
        "agent_count": np.array([len(f.agent_ids) for f in frames], dtype=np.int64),
        "agent_boxes": boxes,
        "agent_valid": valid,
        "agent_boxes_now": now,
        "agent_class": cls,
        "agent_ids": ids,
        "agent_velocity": velocity,
        "intrinsics": first.intrinsics,
        "cam_to_ego": first.cam_to_ego,
        "post_rot": first.post_rot,
        "post_tran": first.post_tran,
    }


@dataclass(frozen=True, eq=False)
class Sample:
    """A training/eval sample: the current frame and its history, newest first.

    ``frames[0]`` is the current frame, ``frames[j]`` the one ``j * 0.5`` s earlier;
    ``stand_in[j]`` is True where that history was missing and the current frame was
    used instead (released behaviour: no fallback to the nearest existing frame).
    """

    frames: tuple[Frame, ...]
    stand_in: tuple[bool, ...]

    @property
    def current(self) -> Frame:
        return self.frames[0]

    @property
    def images(self) -> np.ndarray:
        """(T, N, H, W, 3) uint8, order [t, t-1, ...]."""
        return np.stack([f.images for f in self.frames])

    @property
    def ego_to_global(self) -> np.ndarray:
        """(T, 4, 4) float64."""
        return np.stack([f.ego_to_global for f in self.frames])

    def can_bus(self, wrap_yaw: bool = True, rotation: str = "quaternion") -> np.ndarray:
        """(T, 18) float32 model input built from the frames' rows (``can_bus_matrix``).

        ``rotation`` is the model's ``can_bus_rotation``: the stored rows hold the
        quaternion; ``released`` rebuilds them with [w, w, w, w] (``can_bus_row``).
        """
        if rotation == "quaternion":
            rows = np.stack([f.can_bus_row for f in self.frames])
        else:
            rows = np.stack([can_bus_row(f.ego_to_global, f.ego_status, rotation) for f in self.frames])
        return can_bus_matrix(rows, wrap_yaw=wrap_yaw)

    def cameras_to_current(self) -> np.ndarray:
        """(T, N, 4, 4) float64: each frame's cameras -> the current ego frame."""
        cur = self.current.ego_to_global
        return np.stack([cameras_to_current(cur, f.ego_to_global, f.cam_to_ego) for f in self.frames])


class SynthDataset:
    """Reader of a directory written by ``write_dataset`` / ``resworld synth``.

    Args:
        root: the dataset directory (holding ``index.json``).

    Frames are decoded on access; per-scene arrays are cached after first use.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        path = self.root / "index.json"
        if not path.is_file():
            raise DatasetFormatError(f"{path} not found: not a synthetic dataset directory")
        self.index = json.loads(path.read_text())
        if self.index.get("format") != FORMAT or self.index.get("version") != FORMAT_VERSION:
            raise DatasetFormatError(
                f"{path}: format {self.index.get('format')!r} v{self.index.get('version')!r}, "
                f"expected {FORMAT!r} v{FORMAT_VERSION}")
        self._scenes = {s["scene_id"]: s for s in self.index["scenes"]}
        self._cache: dict[str, tuple[dict, dict[str, np.ndarray]]] = {}
        self.frame_interval_s = float(self.index["frame_interval_s"])
        self.history_step = int(round(KEYFRAME_INTERVAL_S / self.frame_interval_s))  # frames per 0.5 s

    @property
    def scene_ids(self) -> list[str]:
        return list(self._scenes)

    def split(self, name: str) -> list[str]:
        """Scene ids of split ``name`` ("train" or "val")."""
        if name not in self.index["splits"]:
            raise KeyError(f"no split {name!r}; have {sorted(self.index['splits'])}")
        return list(self.index["splits"][name])

    def num_frames(self, scene_id: str) -> int:
        return int(self._scenes[scene_id]["num_frames"])

    def __len__(self) -> int:
        return sum(int(s["num_frames"]) for s in self._scenes.values())

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def _scene(self, scene_id: str) -> tuple[dict, dict[str, np.ndarray]]:
        if scene_id not in self._scenes:
            raise KeyError(f"no scene {scene_id!r} in {self.root}")
        if scene_id not in self._cache:
            sdir = self.root / self._scenes[scene_id]["dir"]
            meta = json.loads((sdir / "scene.json").read_text())
            with np.load(sdir / "arrays.npz") as z:
                arrays = {k: z[k] for k in z.files}
            self._cache[scene_id] = (meta, arrays)
        return self._cache[scene_id]

    def frame(self, scene_id: str, index: int) -> Frame:
        """Frame ``index`` of a scene, with images (and depth, when written) decoded."""
        from PIL import Image

        meta, arr = self._scene(scene_id)
        if not 0 <= index < len(meta["frames"]):
            raise IndexError(f"frame {index} outside {scene_id} (0..{len(meta['frames']) - 1})")
        fm = meta["frames"][index]
        sdir = self.root / self._scenes[scene_id]["dir"]
        images = np.stack([np.asarray(Image.open(sdir / p).convert("RGB")) for p in fm["images"]])
        n, h, w = images.shape[:3]
        if self.index.get("has_depth", False):
            with np.load(sdir / "depth.npz") as z:
                depth = z[f"{index:06d}"].astype(np.float32)
        else:
            depth = np.zeros((n, h, w), dtype=np.float32)
        a = int(arr["agent_count"][index])
        return Frame(
            scene_id=scene_id,
            index=int(fm["index"]),
            timestamp=float(fm["timestamp"]),
            tick=int(fm["tick"]),
            is_keyframe=bool(fm["is_keyframe"]),
            camera_names=tuple(meta["camera_names"]),
            images=images,
            depth=depth,
            intrinsics=arr["intrinsics"],
            cam_to_ego=arr["cam_to_ego"],
            post_rot=arr["post_rot"],
            post_tran=arr["post_tran"],
            ego_to_global=arr["ego_to_global"][index],
            ego_status=arr["ego_status"][index],
            can_bus_row=arr["can_bus_row"][index],
            command=int(arr["command"][index]),
            gt_future=arr["gt_future"][index],
            gt_future_valid=arr["gt_future_valid"][index],
            agent_boxes=arr["agent_boxes"][index][:, :a],
            agent_valid=arr["agent_valid"][index][:, :a],
            agent_class=arr["agent_class"][index][:a],
            agent_ids=arr["agent_ids"][index][:a],
            agent_boxes_now=arr["agent_boxes_now"][index][:a],
            # datasets written before velocities were stored read as standing agents
            agent_velocity=arr["agent_velocity"][index][:a] if "agent_velocity" in arr else np.zeros((a, 2)),
        )

    def frames(self, split: str | None = None) -> Iterator[Frame]:
        """Every frame of the dataset (or of one split), scene by scene, in time order."""
        for scene_id in self.split(split) if split else self.scene_ids:
            for i in range(self.num_frames(scene_id)):
                yield self.frame(scene_id, i)

    def history_indices(self, scene_id: str, index: int, num_history: int = 2) -> list[tuple[int, bool]]:
        """(frame index, stood in) for [t, t-0.5 s, ...]; missing history -> (index, True)."""
        out = [(index, False)]
        for j in range(1, num_history + 1):
            past = index - j * self.history_step
            out.append((past, False) if past >= 0 else (index, True))
        return out

    def sample(self, scene_id: str, index: int, num_history: int = 2) -> Sample:
        """The sample whose current frame is ``index``; history 0.5 s apart, newest first."""
        picks = self.history_indices(scene_id, index, num_history)
        decoded: dict[int, Frame] = {}
        for i, _ in picks:
            if i not in decoded:
                decoded[i] = self.frame(scene_id, i)
        return Sample(tuple(decoded[i] for i, _ in picks), tuple(s for _, s in picks))

    def samples(self, split: str | None = None, num_history: int = 2,
                require_future: bool = False) -> Iterator[Sample]:
        """Samples of every frame (of a split); ``require_future`` keeps only frames with
        all 6 future steps inside the scene (the metric's ``fut_valid_flag``)."""
        for scene_id in self.split(split) if split else self.scene_ids:
            _, arr = self._scene(scene_id)
            for i in range(self.num_frames(scene_id)):
                if require_future and not bool(np.all(arr["gt_future_valid"][i])):
                    continue
                yield self.sample(scene_id, i, num_history)
