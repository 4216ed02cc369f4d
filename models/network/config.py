"""Network configuration: one frozen dataclass per preset, every default commented."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from mcop_edge.runtime.grid import EgoGrid

from .aar import COMPRESS_MODES
from .backbone import FIRST_STRIDES
from .cafi import HEAD_ACTIVATIONS
from .dmpg import DMPGConfig

DEPTH_SPACES = ("camera", "height")  # what the depth head's bins measure (MCOPConfig.depth_space)


@dataclass(frozen=True)
class MCOPConfig:
    preset: str = "tiny"
    image_size: tuple[int, int] = (256, 128)  # (W, H) of every camera
    num_cameras: int = 1
    output_grid: EgoGrid = EgoGrid((64, 64, 16), (1.5625, 1.5625, 1.6))  # labels' grid [X, Y, Z]
    query_downsample: tuple[int, int, int] = (2, 2, 4)  # output cells per voxel query along x, y, z
    backbone_depth: int = 18  # ResNet-18/34/50/101
    backbone_width: int = 16  # base width (64 = torchvision's)
    backbone_weights: str | None = None  # local checkpoint to initialise the ResNet from
    # stride of the FPN's first level: 8 (levels at 8, 16, 32 and the extra ones) or 4 (4, 8, 16, …:
    # twice the pixels per car; stage 4 only enters the top-down sum); the image heads read stride 8
    first_stride: int = 8
    fpn_extra_levels: int = 0  # FPN levels beyond the first three (1 gives the paper's stride 64)
    embed_dims: int = 64  # channels of FPN maps and voxel queries
    num_heads: int = 4
    anchors: int = 4  # reference heights per voxel query
    image_points: int = 2  # sampling points per anchor, head and level
    voxel_points: int = 4  # Cross-Voxel Attention points per head and z-slice
    safe_layers: int = 2
    ffn_dims: int = 128
    # depth-aware Voxel-Image Attention (depth.py): bins of camera z over [0, depth_max) m on the
    # stride-8 map, plus "nothing in the grid"; 0 turns it off (checkpoints from before it load so)
    depth_bins: int = 0
    depth_max: float = 120.0
    # with depth_bins: True, the attention weighs its anchors by the depth head; False, the head is only
    # an auxiliary target of the backbone (training only, like image_classes, and not exported)
    depth_attention: bool = True
    # with depth_bins, where each cell's ray meets the ground plane (the top of the labels' ground layer,
    # z = one voxel), from the calibration (depth.py, `ground_plane_depth`). depth_prior: the depth head
    # reads it; ground_gate: the gate takes it on the pixels the image class head calls ground, road or
    # nothing, and the head's own depth elsewhere (needs image_classes and depth_attention)
    depth_prior: bool = False
    ground_gate: bool = False
    # with depth_bins, what the depth head's bins measure: "camera", camera z over [0, depth_max) m;
    # "height", the height of the surface each pixel sees above the grid's floor, over the output grid's
    # height (depth_bins = Z: the labels' own levels). An anchor's height is known without the camera's
    # pose, and the ground is at height 0 in every image (depth.py, `first_hit_height`); depth_max still
    # bounds the ray march of the targets
    depth_space: str = "camera"
    ray_depth: bool = False  # the image attention reads its anchors' camera depth (depth.py, RayDepthMix)
    line_of_sight: bool = False  # each output voxel samples the stride-8 map for the decoder (line_of_sight.py)
    image_classes: bool = False  # auxiliary per-pixel classes on the stride-8 map (image_aux.py), training only
    # with image_classes: one more image class, a vehicle that reaches above 3.2 m (a bus, not a car), so that the
    # backbone learns which vehicles are tall (image_targets.py, `mark_tall_vehicles`)
    tall_vehicles: bool = False
    compress: str = "aar"  # aar | avg | conv | none
    bev_channels: int = 8  # transmitted channels (the paper's 1.19 MB at 250² implies about 5)
    aar_threshold: float = 0.5  # θ on the auxiliary occupancy probability
    # training only (the forward is the same either way, so it is not part of the model fingerprint):
    # gradient of the task loss through M_z (docs/MODEL.md); `mcop-edge train` turns it on by default
    aar_straight_through: bool = field(default=False, metadata={"training_only": True})
    dmpg: DMPGConfig = field(default_factory=DMPGConfig)
    lift_channels: int = 16
    fuse_channels: int = 32
    decoder_channels: int = 16
    # a residual 3 × 3 × 3 convolution in the decoder where it reaches the output's x-y resolution, so that
    # output voxels see their neighbours there (cafi.py, RefineBlock3d); a fine-tune may add it
    decoder_refine: bool = False
    head_hidden: int = 128
    # the occupancy head's hidden activation: the paper's softplus, or relu (onnxruntime fuses it into the
    # convolution before it) or silu, both cheaper on the CPU (softplus is a fifth of the fusion graph: docs/EXPORT.md)
    head_activation: str = "softplus"
    num_classes: int = 7
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  # RGB, on [0, 1] images
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def __post_init__(self) -> None:
        if self.embed_dims % self.num_heads:
            raise ValueError(f"embed_dims must be divisible by num_heads, got embed_dims={self.embed_dims} "
                             f"and num_heads={self.num_heads}")
        if self.first_stride not in FIRST_STRIDES:
            raise ValueError(f"first_stride must be one of {FIRST_STRIDES}, got {self.first_stride}")
        if self.depth_prior and not self.depth_bins:
            raise ValueError("depth_prior is an input of the depth head: it needs depth_bins > 0")
        if self.ground_gate and not (self.depth_gate and self.image_classes):
            raise ValueError("ground_gate mixes the ground plane into the depth gate where the image class head "
                             "sees ground: it needs depth_bins > 0, depth_attention and image_classes")
        if self.tall_vehicles and not self.image_classes:
            raise ValueError("tall_vehicles is a class of the image class head: it needs image_classes")
        if self.depth_space not in DEPTH_SPACES:
            raise ValueError(f"unknown depth_space {self.depth_space!r}; choose one of {DEPTH_SPACES}")
        if self.depth_space == "height" and (not self.depth_bins or self.depth_prior or self.ground_gate):
            raise ValueError("depth_space 'height' bins the depth head by height: it needs depth_bins > 0, and the "
                             "ground plane's camera depth (depth_prior, ground_gate) is not in its bins")
        if self.head_activation not in HEAD_ACTIVATIONS:
            raise ValueError(f"unknown head_activation {self.head_activation!r}; "
                             f"choose one of {sorted(HEAD_ACTIVATIONS)}")
        if self.compress not in COMPRESS_MODES:
            raise ValueError(f"unknown compress mode {self.compress!r}; choose one of {COMPRESS_MODES}")
        if self.compress != "aar":  # only AAR has a valid mask; other modes store False, so configs compare equal
            object.__setattr__(self, "aar_straight_through", False)
        for n, d in zip(self.output_grid.shape, self.query_downsample):
            if d < 1 or n % d:
                raise ValueError(f"output grid {self.output_grid.shape} is not divisible by query_downsample "
                                 f"{self.query_downsample}")

    @property
    def query_grid(self) -> EgoGrid:
        g = self.output_grid
        return EgoGrid(tuple(n // d for n, d in zip(g.shape, self.query_downsample)),
                       tuple(s * d for s, d in zip(g.voxel_size, self.query_downsample)))

    @property
    def num_levels(self) -> int:
        return 3 + self.fpn_extra_levels

    @property
    def depth_gate(self) -> bool:
        """True when the depth head gates the image attention (depth.py), so that a known depth can stand in."""
        return self.depth_bins > 0 and self.depth_attention

    @property
    def depth_range(self) -> float:
        """Metres that the depth head's bins cover, from 0: depth_max of camera z, or the output grid's height."""
        return self.output_grid.extent[2] if self.depth_space == "height" else self.depth_max

    @property
    def stride8_level(self) -> int:
        """Index of the stride-8 FPN level, which the depth, image class and line-of-sight heads read."""
        return 1 if self.first_stride == 4 else 0


PRESETS = {
    "tiny": MCOPConfig(),
    "paper": MCOPConfig(preset="paper", image_size=(1600, 900), output_grid=EgoGrid((250, 250, 64), (0.4, 0.4, 0.4)),
                        query_downsample=(2, 2, 8), backbone_depth=101, backbone_width=64, fpn_extra_levels=1,
                        embed_dims=128, num_heads=8, safe_layers=3, ffn_dims=256, bev_channels=5,
                        lift_channels=32, fuse_channels=64, decoder_channels=32),
}


def network_config(preset: str, **overrides) -> MCOPConfig:
    """The preset's configuration with `overrides` (field=value) applied; ValueError on unknown names."""
    if preset not in PRESETS:
        raise ValueError(f"unknown network preset {preset!r}; choose one of {sorted(PRESETS)}")
    return replace(PRESETS[preset], **overrides)
