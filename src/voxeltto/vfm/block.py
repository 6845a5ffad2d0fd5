"""Pre-norm transformer block (DINOv2 style): LayerScale on both residual branches.

The FFN is a GELU MLP (``fc1``/``fc2``) or DA3-GIANT's SwiGLU (``w12``/``w3``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .attention import Attention

__all__ = ["Block", "Mlp", "SwiGLU", "LayerScale", "swiglu_hidden"]


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def swiglu_hidden(hidden: int) -> int:
    """DINOv2's SwiGLU width: 2/3 of the MLP width, rounded up to a multiple of 8."""
    return (int(hidden * 2 / 3) + 7) // 8 * 8


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        h = swiglu_hidden(hidden)
        self.w12 = nn.Linear(dim, 2 * h)
        self.w3 = nn.Linear(h, dim)

    def forward(self, x: Tensor) -> Tensor:
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(a) * b)


class Block(nn.Module):
    """x: (B, T, C) -> (B, T, C).

    ``ln_eps`` is 1e-6 in the ViT and 1e-5 (LayerNorm's default) in the camera-encoder trunk.
    """

    def __init__(self, dim: int, num_heads: int, *, mlp_ratio: float = 4.0, ffn: str = "mlp",
                 qk_norm: bool = False, ls_init: float = 1.0, ln_eps: float = 1e-6) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim, eps=ln_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, ls_init)
        self.norm2 = nn.LayerNorm(dim, eps=ln_eps)
        self.mlp = SwiGLU(dim, hidden) if ffn.startswith("swiglu") else Mlp(dim, hidden)
        self.ls2 = LayerScale(dim, ls_init)

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))
