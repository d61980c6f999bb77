"""Typed configuration of the ResWorld network.

One frozen dataclass per part, assembled into :class:`ResWorldConfig`. Two named
configs exist: ``official`` (the numbers of the authors' released model, see
``docs/model.md`` and the reference fact sheet) and ``tiny`` (the CPU default this
service ships with: same module types and code paths, smaller everywhere).

Coordinate frames (see ``docs/model.md``):

* **ego frame**: x forward, y left, z up, metres; the BEV grid lives here.
* **planning frame**: x right, y forward (nuScenes LIDAR_TOP convention); the
  trajectories live here as per-step offsets (metres, one step = ``step_s``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

TemporalMode = Literal["project", "warp"]
ResidualMode = Literal["official", "paper"]
RefPointMode = Literal["official", "geometric"]
CameraVectorMode = Literal["key", "own"]
CanBusRotationMode = Literal["released", "quaternion"]  # resworld.geometry.CAN_BUS_ROTATIONS

CAMERA_ORDER_OFFICIAL = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)

# Driving command index order of the released code (VAD converter): the final GT
# lateral position decides (x >= 2 m right, x <= -2 m left, else straight).
from resworld.commands import COMMANDS  # noqa: F401  (re-exported: configs name their modes by it)


@dataclass(frozen=True)
class ImageConfig:
    """Camera input and image stage (backbone, FPN, depth net).

    Args:
        num_cams: cameras per frame, in ``camera_order``.
        height, width: network input size in pixels (after resize/crop).
        backbone_depth: ResNet depth (18, 34 or 50).
        backbone_width: channels of the ResNet stem (64 = torchvision widths).
        neck_channels: FPN output channels (also the depth net's in/mid channels).
        context_channels: frustum feature channels (C of the BEV before the encoder).
        aspp_mid_channels: channels of each ASPP branch.
        aspp_dilations: dilations of the three 3x3 ASPP branches.
        depth_min, depth_max, depth_step: depth bins in metres; D = (max - min) / step.
        downsample: image stride of the feature map fed to the depth net (16).
        mean, std: normalisation in RGB order, 0..255 scale.
        bgr: feed channels as [B, G, R] (the released code's quirk) after normalising
            with ``mean``/``std`` applied position-wise, as mmcv's imnormalize did.
    """

    num_cams: int = 6
    camera_order: tuple[str, ...] = CAMERA_ORDER_OFFICIAL
    height: int = 256
    width: int = 704
    backbone_depth: int = 50
    backbone_width: int = 64
    neck_channels: int = 512
    context_channels: int = 80
    aspp_mid_channels: int = 96
    aspp_dilations: tuple[int, int, int] = (6, 12, 18)
    depth_min: float = 1.0
    depth_max: float = 35.0
    depth_step: float = 0.5
    downsample: int = 16
    mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    bgr: bool = True

    @property
    def depth_bins(self) -> int:
        return int(round((self.depth_max - self.depth_min) / self.depth_step))

    @property
    def feature_size(self) -> tuple[int, int]:
        """(H, W) of the stride-``downsample`` feature map."""
        return self.height // self.downsample, self.width // self.downsample

    @property
    def camera_vector_dim(self) -> int:
        # fx fy cx cy, post_rot 2x2 + post_tran 2, bda 5, cam->ego 3x4 (official: 27)
        return 4 + 6 + 5 + 12


@dataclass(frozen=True)
class BevConfig:
    """BEV grid (ego frame) and the BEV encoder.

    The view transform samples a ``rows x cols`` grid of ground points (z = 0):
    rows follow ego **y** (left) over ``y_range``, columns ego **x** (forward) over
    ``x_range`` (the released layout). The encoder halves it (stride 2) to the
    head's grid.

    Args:
        x_range: (min, max) of ego x (forward) in metres, spanned by the columns.
        y_range: (min, max) of ego y (left) in metres, spanned by the rows.
        rows, cols: view-transform grid size.
        pre_process_blocks: BasicBlocks of the per-frame pre-process net.
        encoder_channels: channels of the three encoder stages (stride 2 each).
        neck_mid_channels: FPN_LSS inner channels (released: 2 x ``embed_dims``).
        embed_dims: BEV embedding channels handed to the head.
    """

    x_range: tuple[float, float] = (-30.0, 30.0)
    y_range: tuple[float, float] = (-15.0, 15.0)
    rows: int = 200
    cols: int = 200
    pre_process_blocks: int = 2
    encoder_channels: tuple[int, int, int] = (160, 320, 640)
    neck_mid_channels: int = 512
    embed_dims: int = 256

    @property
    def head_size(self) -> tuple[int, int]:
        """(rows, cols) of the BEV embedding the head sees."""
        return self.rows // 2, self.cols // 2


@dataclass(frozen=True)
class HeadConfig:
    """ResWorld planning head (TR-World + FGTR).

    Args:
        num_tokens: scene tokens N_s of the TokenLearners.
        num_heads: attention heads (MHA and deformable attention).
        num_points: deformable sampling points per head.
        num_modes: command modes (right, left, straight).
        fut_steps: waypoints N_t per mode (one per ``step_s``).
        ffn_dims: transformer FFN hidden size.
        latent_layers, way_layers, res_layers: depths of the three decoders.
        tokenlearner_hidden: hidden size of the TokenLearner MLP.
        fuser_hidden: TokenFuser mix size (hidden of its MLP and its dense layer).
        can_bus_dims: length of the per-frame CAN-bus/ego vector.
    """

    num_tokens: int = 16
    num_heads: int = 8
    num_points: int = 8
    num_modes: int = 3
    fut_steps: int = 6
    ffn_dims: int = 512
    latent_layers: int = 3
    way_layers: int = 1
    res_layers: int = 3
    tokenlearner_hidden: int = 64
    fuser_hidden: int = 64
    can_bus_dims: int = 18


@dataclass(frozen=True)
class Flags:
    """Paper-vs-released-code switches and ablations (``docs/model.md`` explains each).

    Args:
        temporal_mode: ``project`` projects history cameras straight into the current
            ego frame (released code); ``warp`` encodes each frame in its own ego
            frame and warps the BEV embedding by ego motion inside the head.
        residuals: ``official`` uses only R_t - R_{t-1}; ``paper`` uses every adjacent
            residual, each through the world model, summed (paper eq. 6).
        ref_points: ``official`` keeps the released (transposed) reference-point
            formula; ``geometric`` maps planning-frame waypoints onto the BEV axes.
        camera_vector: ``key`` builds the depth net's camera vector from the current
            frame's extrinsics for every frame (released code); ``own`` uses each
            frame's own extrinsics (exact per-frame caching).
        use_tr_world: TR-World (residual tokens, world model, TokenFuser). Off: the
            FGTR samples B_fuse directly.
        use_fgtr: FGTR refinement. Off: the final trajectory equals the prior.
        future_supervision: train-time L1 on B_future against the next frame's BEV
            (the paper's ablation; off in the paper's model).
        ego_status: the paper's "+ ego status" variant ("in planner", as BEVPlanner):
            the current frame's CAN-bus vector is embedded and added to the waypoint
            queries. Off in the released model (its state_dict has no such keys).
        residual_refinement: the refinement MLP (``ego_fut_decoder``) predicts a
            per-step correction added to the prior's per-step offsets
            (``final = prior + MLP(W)``) instead of the whole trajectory (eq. 9 and
            the released code regress ``final = MLP(W)``). Same state_dict keys; an
            experiment, off in ``official`` and ``tiny``.
    """

    temporal_mode: TemporalMode = "project"
    residuals: ResidualMode = "official"
    ref_points: RefPointMode = "official"
    camera_vector: CameraVectorMode = "key"
    use_tr_world: bool = True
    use_fgtr: bool = True
    future_supervision: bool = False
    ego_status: bool = False
    residual_refinement: bool = False


@dataclass(frozen=True)
class LossConfig:
    """Training objective (released weighting: 10 x L1 mean over all elements)."""

    plan_weight: float = 10.0
    prior_weight: float = 10.0
    depth_weight: float = 0.1
    future_weight: float = 1.0


@dataclass(frozen=True)
class ResWorldConfig:
    """The whole network.

    Args:
        name: config name (``official``, ``tiny``).
        num_frames: k + 1 frames per prediction, order [t, t-1, ..., t-k].
        history_spacing_s: time between the frames the model was trained on.
        history_tolerance_s: how far a history frame may sit from its target time.
        step_s: time between waypoints.
        can_bus_wrap_yaw: wrap the CAN-bus yaw difference into (-180, 180] degrees;
            the released code does not (``docs/conventions.md``). An input
            convention the model was trained with, so it travels with the config.
        can_bus_rotation: what the CAN-bus entries [3:7] hold. ``released``:
            [w, w, w, w], the rotation quaternion's scalar part four times with the
            logged sign (what the released pipeline built, so every converted released
            checkpoint); ``quaternion``: the unit quaternion (w, x, y, z) with w >= 0
            (the models trained here). A config without the field means ``quaternion``.
    """

    name: str = "official"
    num_frames: int = 3
    history_spacing_s: float = 0.5
    history_tolerance_s: float = 0.15
    step_s: float = 0.5
    can_bus_wrap_yaw: bool = True
    can_bus_rotation: CanBusRotationMode = "quaternion"
    image: ImageConfig = field(default_factory=ImageConfig)
    bev: BevConfig = field(default_factory=BevConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    flags: Flags = field(default_factory=Flags)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        if self.can_bus_rotation not in ("released", "quaternion"):
            raise ValueError(f"can_bus_rotation must be 'released' or 'quaternion', got {self.can_bus_rotation!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ResWorldConfig":
        parts = {"image": ImageConfig, "bev": BevConfig, "head": HeadConfig, "flags": Flags, "loss": LossConfig}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key in parts:
                kwargs[key] = _build(parts[key], value)
            else:
                kwargs[key] = value
        return cls(**kwargs)

    @classmethod
    def from_json(cls, text: str) -> "ResWorldConfig":
        return cls.from_dict(json.loads(text))

    def replace(self, **changes: Any) -> "ResWorldConfig":
        """Copy with top-level fields or ``part__field`` keys changed.

        ``cfg.replace(flags__temporal_mode="warp", num_frames=2)``
        """
        top: dict[str, Any] = {}
        nested: dict[str, dict[str, Any]] = {}
        for key, value in changes.items():
            if "__" in key:
                part, sub = key.split("__", 1)
                nested.setdefault(part, {})[sub] = value
            else:
                top[key] = value
        for part, subs in nested.items():
            top[part] = dataclasses.replace(getattr(self, part), **subs)
        return dataclasses.replace(self, **top)


def _build(kind: type, value: Any) -> Any:
    if isinstance(value, kind):
        return value
    if not isinstance(value, dict):
        raise ValueError(f"{kind.__name__} expects an object, got {type(value).__name__}")
    names = {f.name: f for f in dataclasses.fields(kind)}
    unknown = set(value) - set(names)
    if unknown:
        raise ValueError(f"unknown {kind.__name__} keys: {sorted(unknown)}")
    # JSON has no tuples: restore them where the dataclass default is one.
    fixed = {}
    for key, item in value.items():
        default = names[key].default
        fixed[key] = tuple(item) if isinstance(default, tuple) and isinstance(item, list) else item
    return kind(**fixed)


def official_config() -> ResWorldConfig:
    """The released model: ResNet-50, 6 x 256 x 704, 256 x 100 x 100 BEV, k = 2."""
    return ResWorldConfig(name="official", can_bus_wrap_yaw=False, can_bus_rotation="released")


def tiny_config() -> ResWorldConfig:
    """CPU default: ResNet-18 at quarter width, 6 x 96 x 256 images, 64 x 64 BEV.

    Same module types and code paths as ``official``; trained here in ``warp`` mode
    with each frame's own camera vector so that the service is exact.
    """
    return ResWorldConfig(
        name="tiny",
        image=ImageConfig(
            height=96,
            width=256,
            backbone_depth=18,
            backbone_width=16,
            neck_channels=64,
            context_channels=32,
            aspp_mid_channels=16,
            depth_min=1.0,
            depth_max=35.0,
            depth_step=1.0,
        ),
        bev=BevConfig(
            rows=64,
            cols=64,
            encoder_channels=(32, 64, 128),
            neck_mid_channels=64,
            embed_dims=64,
        ),
        head=HeadConfig(
            num_tokens=16,
            num_heads=4,
            num_points=4,
            ffn_dims=128,
            latent_layers=2,
            way_layers=1,
            res_layers=2,
            tokenlearner_hidden=32,
            fuser_hidden=32,
        ),
        flags=Flags(temporal_mode="warp", camera_vector="own", residuals="paper", ref_points="geometric"),
    )


CONFIGS = {"official": official_config, "tiny": tiny_config}


def get_config(name: str) -> ResWorldConfig:
    try:
        return CONFIGS[name]()
    except KeyError:
        raise ValueError(f"unknown config {name!r}; choose from {sorted(CONFIGS)}") from None
