"""Architecture config of the DA3-compatible backbone, with the four released any-view presets.

Field names follow the parity fixtures' ``config.json`` (``embed_dim``, ``depth``, ``num_heads``,
``ffn_layer``, ``alt_start``, ``qknorm_start``, ``rope_start``, ``out_layers``, ``head_features``,
``head_out_channels``, ``cam_enc_heads``) so a fixture config loads as it is; everything else is
DA3's default.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from voxeltto.core.config import Config, ConfigError, register_preset

__all__ = ["DA3Config", "HUB_IDS"]

# Hub repositories of the official checkpoints, per preset (the message for a missing file).
HUB_IDS = {
    "da3-small": "depth-anything/DA3-SMALL",
    "da3-base": "depth-anything/DA3-BASE",
    "da3-large": "depth-anything/DA3-LARGE-1.1",
    "da3-giant": "depth-anything/DA3-GIANT-1.1",
}


@dataclass
class DA3Config(Config):
    """DA3 any-view network (DinoV2 ViT + camera encoder/decoder + DualDPT)."""

    name: str = "vits"
    """Vits / vitb / vitl / vitg: only a label (the fields below decide)"""
    embed_dim: int = 384
    """Token width C of the ViT (the out layers' patch features are 2C wide)."""
    depth: int = 12
    """Number of transformer blocks."""
    num_heads: int = 6
    """Attention heads per block: must divide embed_dim into a head width that is a multiple of 4 (RoPE)."""
    ffn_layer: str = "mlp"
    """"mlp" (GELU) or "swiglufused" (DA3-GIANT)"""
    alt_start: int = 4
    """First block with camera tokens / alternating attention (-1: none)"""
    qknorm_start: int = 4
    """First block with LayerNorm on queries and keys (-1: none)."""
    rope_start: int = 4
    """First block with 2D rotary position embedding (-1: none)."""
    out_layers: list[int] = field(default_factory=lambda: [5, 7, 9, 11])
    """The four 0-based blocks whose tokens are output: DualDPT's (and the voxel head's) levels, resized x4,
    x2, x1 and x1/2 in that order; the camera decoder reads the last one's camera token."""
    head_features: int = 64
    """Width of DualDPT's fusion blocks (and of the GS head's)."""
    head_out_channels: list[int] = field(default_factory=lambda: [48, 96, 192, 384])
    """Channels of DualDPT's 1x1 projections of the four out layers (and of the GS head's)."""
    cam_enc_heads: int = 16
    """Attention heads of the camera encoder's blocks."""
    patch_size: int = 14
    """Patch edge in pixels; image sides must be multiples of it (this field and those below: DA3's defaults,
    not in the fixture configs)."""
    img_size: int = 518
    """Pos_embed grid: 37 x 37 + the class slot."""
    mlp_ratio: float = 4.0
    """FFN hidden width / embed_dim (SwiGLU: 2/3 of that width, rounded up to a multiple of 8)."""
    rope_freq: float = 100.0
    """RoPE base frequency (<= 0: no RoPE)."""
    cat_token: bool = True
    """Out layers give concat(local, global) tokens, 2C wide as the heads expect (False: the block's, C)."""
    cam_enc_depth: int = 4
    """Transformer blocks of the camera encoder."""
    gs_head: bool = False
    """DA3-GIANT ships GSDPT weights: build them so checkpoints load strictly."""
    dpt_chunk: int = 8
    """Views per DualDPT chunk (memory), as DA3."""

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads:
            raise ConfigError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if (self.embed_dim // self.num_heads) % 4:
            raise ConfigError("head dim must be divisible by 4 for 2D RoPE")
        if self.ffn_layer not in ("mlp", "swiglufused", "swiglu"):
            raise ConfigError(f"ffn_layer must be 'mlp' or 'swiglufused', got {self.ffn_layer!r}")
        if len(self.out_layers) != 4 or len(self.head_out_channels) != 4:
            raise ConfigError("DA3 needs exactly 4 out_layers and 4 head_out_channels")
        if any(not 0 <= i < self.depth for i in self.out_layers):
            raise ConfigError(f"out_layers {self.out_layers} outside 0..{self.depth - 1}")
        if self.alt_start == -1:
            raise ConfigError("alt_start = -1 (mono/metric DA3) is not supported: no camera tokens")

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def global_blocks(self) -> list[int]:
        """Blocks attending across all views: odd index >= alt_start (DA3's schedule)."""
        return [i for i in range(self.depth) if i >= self.alt_start and i % 2 == 1]

    @classmethod
    def from_fixture(cls, path: str | Path) -> DA3Config:
        """Config from a parity fixture's ``config.json`` (or the folder holding it)."""
        path = Path(path)
        if path.is_dir():
            path = path / "config.json"
        if not path.is_file():
            raise ConfigError(f"fixture config not found: {path}")
        return cls.from_dict(json.loads(path.read_text()))


@register_preset("da3-small")
def _small() -> DA3Config:
    return DA3Config()


@register_preset("da3-base")
def _base() -> DA3Config:
    return DA3Config(name="vitb", embed_dim=768, num_heads=12, head_features=128,
                     head_out_channels=[96, 192, 384, 768])


@register_preset("da3-large")
def _large() -> DA3Config:
    return DA3Config(name="vitl", embed_dim=1024, depth=24, num_heads=16, alt_start=8, qknorm_start=8,
                     rope_start=8, out_layers=[11, 15, 19, 23], head_features=256,
                     head_out_channels=[256, 512, 1024, 1024])


@register_preset("da3-giant")
def _giant() -> DA3Config:
    return DA3Config(name="vitg", embed_dim=1536, depth=40, num_heads=24, ffn_layer="swiglufused",
                     alt_start=13, qknorm_start=13, rope_start=13, out_layers=[19, 27, 33, 39],
                     head_features=256, head_out_channels=[256, 512, 1024, 1024], gs_head=True)
