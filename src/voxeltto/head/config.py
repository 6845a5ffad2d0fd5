"""Configs of the voxel-aligned Gaussian head, with presets paired to the VFM presets.

Widths at ``da3-giant`` are chosen so the trainable head has 75.3 M parameters (the paper's
figure; we land at 74.65 M, -0.9 %, checked in ``tests/test_model.py``): a 256-wide feature DPT
like DA3's own head (35.6 M; its output branch runs at the fusion resolution, see
:mod:`.feature_dpt`), a four-level sparse U-Net 64-128-256-408 with two residual blocks per level
and side (38.9 M) and a 256-wide decoder (0.2 M).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from voxeltto.core.config import Config, ConfigError, register_preset

__all__ = ["FeatureDPTConfig", "VoxelConfig", "UNetConfig", "DecoderConfig", "HeadConfig"]


@dataclass
class FeatureDPTConfig(Config):
    """Trainable DPT on the VFM's four out layers -> dense per-pixel features at input resolution."""

    dim_in: int = 768
    """2C of the VFM (patch tokens are concat(local, global))"""
    features: int = 64
    """Width of the fusion (RefineNet) blocks that all four levels are mapped to."""
    out_channels: list[int] = field(default_factory=lambda: [48, 96, 192, 384])
    """Channels of the four out layers' 1x1 projections, resized to x4, x2, x1 and x1/2 of the token grid."""
    feature_dim: int = 32
    """C of the lifted per-pixel feature."""
    image_channels: int = 16
    """Full-resolution RGB branch, fused 1x1 with the upsampled features."""
    patch_size: int = 14
    """The VFM's patch edge in pixels (must equal ``vfm.patch_size``; image sides are multiples of it)."""
    chunk: int = 8
    """Views per chunk (memory)"""


@dataclass
class VoxelConfig(Config):
    """Lifting and voxelisation; lengths are in the normalised scene units (see head.normalize).

    ``size_unit``: ``"frame"`` (``voxel_size`` is a length in the normalised frame), ``"footprint"``
    (``voxel_size`` is a multiple of the input views' median pixel footprint z / sqrt(fx fy), so
    the grid follows the image resolution and is the same in every frame: training, posed and
    unposed runs alike) or ``"metric"`` (the paper's 0.002 m, § Ablation Studies: a length in
    the given cameras' units, metres for ScanNet++ / Replica / ARKitScenes; runs without given
    cameras have no units and use the frame's length).
    """

    voxel_size: float = 0.002
    """Voxel edge (> 0): a length in the normalised frame, or a multiple of the median pixel footprint (see
    ``size_unit``)."""
    conf_percentile: float | None = None
    """Drop each view's least confident pixels first."""
    chunk_views: int = 4
    """Views lifted into the voxel grid at a time (memory)."""
    size_unit: str = "frame"
    """What ``voxel_size`` counts in: "frame", "footprint" or "metric" (see the class docstring)."""
    weighting: str = "sigmoid"
    """What weights the voxel means x_v, a_v, f_v: "sigmoid" (1 - 1/kappa_l, in (0, 1)) or "paper" (kappa_l
    itself, § Network Architecture); k_v is min_l (1 - 1/kappa_l) under both (head.lift)."""

    def __post_init__(self) -> None:
        if self.weighting not in ("sigmoid", "paper"):
            raise ConfigError(f"voxel.weighting must be 'sigmoid' or 'paper', got {self.weighting!r}")
        if self.size_unit not in ("frame", "footprint", "metric"):
            raise ConfigError(f"voxel.size_unit must be 'frame', 'footprint' or 'metric', got "
                              f"{self.size_unit!r}")
        if not self.voxel_size > 0:
            raise ConfigError(f"voxel.voxel_size must be positive, got {self.voxel_size}")


@dataclass
class UNetConfig(Config):
    channels: list[int] = field(default_factory=lambda: [32, 64])
    """Feature width of each level, finest first: one level per entry, each next one on a grid of half the
    resolution (k2/s2); the output has ``channels[0]`` features per voxel."""
    blocks: int = 1
    """Residual blocks (two SubM k3 convs each) per level and side."""
    backend: str = "auto"
    """"torch", "spconv" or "auto" (spconv on CUDA, torch elsewhere)"""


@dataclass
class DecoderConfig(Config):
    """Self-splitting decoder: every voxel -> ``gaussians_per_voxel`` Gaussians.

    ``scale_unit``: the length the ``scale_*_voxels`` bounds and prior are counted in: ``"voxel"``
    (the voxel size) or ``"footprint"`` (each voxel's mean pixel footprint u_v, so an untrained
    Gaussian covers the same fraction of a pixel at any resolution and voxel size).
    """

    gaussians_per_voxel: int = 2
    """Gaussians each voxel splits into: 1, 2 or 4."""
    hidden: int = 64
    """Hidden width of the geometry and the appearance MLP."""
    sh_degree: int = 2
    """Spherical-harmonics degree of the Gaussians' colours, 0..3."""
    offset_voxels: float = 2.0
    """|centre - x_v| <= this many voxel sizes per axis."""
    scale_min_voxels: float = 0.05
    """Lower bound of a Gaussian's per-axis scale, in ``scale_unit`` lengths."""
    scale_max_voxels: float = 4.0
    """Upper bound of a Gaussian's per-axis scale, in ``scale_unit`` lengths."""
    scale_prior_voxels: float = 1.0
    """The untrained head's scale."""
    opacity_prior: float = 0.9
    """The untrained head's opacity."""
    split_spread_voxels: float = 0.25
    """Fixed offsets that tell the n children apart at init."""
    scale_unit: str = "voxel"
    """What the ``scale_*_voxels`` bounds and prior count in: "voxel" or "footprint" (see above)."""

    def __post_init__(self) -> None:
        if self.scale_unit not in ("voxel", "footprint"):
            raise ConfigError(f"decoder.scale_unit must be 'voxel' or 'footprint', got {self.scale_unit!r}")
        if self.gaussians_per_voxel not in (1, 2, 4):
            raise ConfigError(f"gaussians_per_voxel must be 1, 2 or 4, got {self.gaussians_per_voxel}")
        if not 0 <= self.sh_degree <= 3:
            raise ConfigError(f"sh_degree must be 0..3, got {self.sh_degree}")
        if not self.scale_min_voxels < self.scale_prior_voxels < self.scale_max_voxels:
            raise ConfigError("need scale_min_voxels < scale_prior_voxels < scale_max_voxels")
        if not 0 < self.opacity_prior < 1:
            raise ConfigError(f"opacity_prior must be in (0, 1), got {self.opacity_prior}")
        if self.split_spread_voxels >= self.offset_voxels:
            raise ConfigError("split_spread_voxels must be smaller than offset_voxels")


@dataclass
class HeadConfig(Config):
    dpt: FeatureDPTConfig = field(default_factory=FeatureDPTConfig)
    """The trainable feature DPT: the VFM's out layers -> per-pixel features."""
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    """Lifting of the pixels and their voxelisation."""
    unet: UNetConfig = field(default_factory=UNetConfig)
    """The sparse 3D U-Net over the occupied voxels."""
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    """The self-splitting decoder: voxel features -> Gaussians."""


def _head(dim_in, features, out_channels, feature_dim, unet, blocks, hidden, image_channels=32) -> HeadConfig:
    return HeadConfig(
        dpt=FeatureDPTConfig(dim_in=dim_in, features=features, out_channels=list(out_channels),
                             feature_dim=feature_dim, image_channels=image_channels),
        unet=UNetConfig(channels=list(unet), blocks=blocks),
        decoder=DecoderConfig(hidden=hidden),
    )


@register_preset("tiny")
def _tiny() -> HeadConfig:
    """For tests: pairs with a tiny VFM whose 2C is 64."""
    return _head(64, 16, [8, 16, 32, 32], 8, [16, 32], 1, 32, image_channels=8)


@register_preset("da3-small")
def _small() -> HeadConfig:
    return _head(768, 64, [48, 96, 192, 384], 32, [32, 64, 128], 1, 64)


@register_preset("da3-base")
def _base() -> HeadConfig:
    return _head(1536, 128, [96, 192, 384, 768], 64, [64, 128, 256], 1, 128)


@register_preset("da3-large")
def _large() -> HeadConfig:
    return _head(2048, 256, [256, 512, 1024, 1024], 64, [64, 128, 256, 408], 2, 256, image_channels=64)


@register_preset("da3-giant")
def _giant() -> HeadConfig:
    return _head(3072, 256, [256, 512, 1024, 1024], 64, [64, 128, 256, 408], 2, 256, image_channels=64)
