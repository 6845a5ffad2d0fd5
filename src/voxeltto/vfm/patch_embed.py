"""Patch embedding and DA3/DINOv2 absolute position-embedding interpolation."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["PatchEmbed", "interpolate_pos_embed"]


class PatchEmbed(nn.Module):
    """(B, 3, H, W) -> (B, h*w, C) with a patch x patch stride-patch convolution."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {self.patch_size}")
        return self.proj(x).flatten(2).transpose(1, 2)


def interpolate_pos_embed(pos_embed: Tensor, h: int, w: int, offset: float = 0.1) -> Tensor:
    """Resample the (1, 1 + M*M, C) learned grid to an h x w patch grid -> (1, 1 + h*w, C).

    As DINOv2/DA3: bicubic without antialiasing, driven by the scale factors
    ``(h + offset) / M`` and ``(w + offset) / M`` (not the output size; the two differ in the
    sampling positions), computed in float32. The raw table is used only for a square M x M grid.
    """
    n = pos_embed.shape[1] - 1
    m = int(math.sqrt(n))
    if m * m != n:
        raise ValueError(f"pos_embed has {n} patch slots, not a square grid")
    if h == m and w == m:
        return pos_embed
    dtype = pos_embed.dtype
    pe = pos_embed.float()
    dim = pe.shape[-1]
    grid = pe[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, scale_factor=((h + offset) / m, (w + offset) / m), mode="bicubic",
                         antialias=False)
    if tuple(grid.shape[-2:]) != (h, w):
        raise ValueError(f"pos-embed interpolation gave {tuple(grid.shape[-2:])}, expected {(h, w)}")
    grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, dim)
    return torch.cat([pe[:, :1], grid], dim=1).to(dtype)
