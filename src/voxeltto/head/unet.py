"""Sparse 3D U-Net over the occupied voxels.

Each level: residual blocks of two submanifold k3 convs (pre-LayerNorm, GELU). Between levels:
k2/s2 down onto unique(floor(c / 2)) and its exact inverse back, so every level's voxel set is
the same on the way down and up (skips add row by row) and the output rows are the input voxels,
in order, which the per-voxel split relies on.
"""

from __future__ import annotations

from torch import nn

from .config import UNetConfig
from .sparse import DownConv3d, SparseGELU, SparseLayerNorm, SparseLinear, SparseTensor, SubMConv3d, UpConv3d

__all__ = ["SparseResBlock", "SparseUNet"]


class SparseResBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm1, self.conv1 = SparseLayerNorm(channels), SubMConv3d(channels, channels)
        self.norm2, self.conv2 = SparseLayerNorm(channels), SubMConv3d(channels, channels)
        self.act = SparseGELU()
        nn.init.zeros_(self.conv2.weight)  # each block starts as the identity

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv1(self.act(self.norm1(x)))
        y = self.conv2(self.act(self.norm2(y)))
        return x.replace(x.feats + y.feats)


class SparseUNet(nn.Module):
    """in_dim -> channels[0] features on the same voxels, through len(channels) levels."""

    def __init__(self, in_dim: int, cfg: UNetConfig) -> None:
        super().__init__()
        c = list(cfg.channels)
        if not c:
            raise ValueError("UNetConfig.channels must not be empty")
        self.stem = SparseLinear(in_dim, c[0])
        self.enc = nn.ModuleList(
            nn.Sequential(*(SparseResBlock(ch) for _ in range(cfg.blocks))) for ch in c
        )
        self.down = nn.ModuleList(DownConv3d(c[i], c[i + 1]) for i in range(len(c) - 1))
        self.up = nn.ModuleList(UpConv3d(c[i + 1], c[i]) for i in range(len(c) - 1))
        self.dec = nn.ModuleList(
            nn.Sequential(*(SparseResBlock(c[i]) for _ in range(cfg.blocks))) for i in range(len(c) - 1)
        )
        self.norm = SparseLayerNorm(c[0])
        self.levels = len(c)

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.stem(x)
        skips = []
        for i, blocks in enumerate(self.enc):
            x = blocks(x)
            if i < len(self.down):
                skips.append(x)
                x = self.down[i](x)
        for i in reversed(range(len(self.up))):
            skip = skips[i]
            x = self.up[i](x, skip)
            x = self.dec[i](x.replace(x.feats + skip.feats))
        return self.norm(x)
