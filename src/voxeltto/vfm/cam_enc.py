"""Camera encoder: known cameras -> one token per view (replaces token 0 at ``alt_start``)."""

from __future__ import annotations

from torch import Tensor, nn

from .block import Block, Mlp
from .pose_encoding import encoder_pose_encoding

__all__ = ["CameraEncoder"]


class CameraEncoder(nn.Module):
    """9-d pose encoding -> MLP -> norm -> 4-block trunk attending across views -> norm.

    w2c: (B, N, 4, 4), K: (B, N, 3, 3) in processed-image pixels -> (B, N, C).
    """

    def __init__(self, dim: int, num_heads: int = 16, depth: int = 4) -> None:
        super().__init__()
        self.pose_branch = Mlp(9, dim // 2, dim)
        self.token_norm = nn.LayerNorm(dim)
        self.trunk = nn.Sequential(*[Block(dim, num_heads, ls_init=0.01, ln_eps=1e-5) for _ in range(depth)])
        self.trunk_norm = nn.LayerNorm(dim)

    def forward(self, w2c: Tensor, K: Tensor, hw: tuple[int, int]) -> Tensor:
        x = self.token_norm(self.pose_branch(encoder_pose_encoding(w2c.float(), K.float(), hw)))
        for blk in self.trunk:
            x = blk(x)
        return self.trunk_norm(x)
