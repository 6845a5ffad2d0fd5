"""2D rotary position embedding as DA3 applies it (VGGT style).

The head dim is split in halves: the first half is rotated by the patch row (y), the second by
the column (x); inside each half the rotation pairs channel i with i + d/4 ("rotate half").
Frequencies are ``base ** (-2k / (d/2))``.

Positions: per-view (local) blocks use (y + 1, x + 1) for patches and (0, 0) for the camera
token; global blocks use (1, 1) for every patch and (0, 0) for the camera token, so RoPE only
separates the camera token from the patches there.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["rope_tables", "apply_rope", "local_positions", "global_positions"]


def local_positions(h: int, w: int, device=None) -> Tensor:
    """(1 + h*w, 2) integer (y, x) positions of [camera token, patches row-major]."""
    ys = torch.arange(h, device=device).repeat_interleave(w)
    xs = torch.arange(w, device=device).repeat(h)
    pos = torch.stack([ys, xs], dim=-1) + 1
    return torch.cat([torch.zeros(1, 2, dtype=pos.dtype, device=device), pos], dim=0)


def global_positions(h: int, w: int, device=None) -> Tensor:
    """(1 + h*w, 2): camera token at 0, every patch at 1."""
    pos = torch.ones(1 + h * w, 2, dtype=torch.long, device=device)
    pos[0] = 0
    return pos


def rope_tables(pos: Tensor, head_dim: int, base: float = 100.0,
                dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """cos and sin (T, head_dim) for positions ``pos`` (T, 2), laid out [y half | x half]."""
    half = head_dim // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=pos.device).float() / half))

    def one(p: Tensor) -> tuple[Tensor, Tensor]:
        ang = p.float()[:, None] * inv_freq[None]
        ang = torch.cat([ang, ang], dim=-1).to(dtype)
        return ang.cos().to(dtype), ang.sin().to(dtype)

    cy, sy = one(pos[:, 0])
    cx, sx = one(pos[:, 1])
    return torch.cat([cy, cx], dim=-1), torch.cat([sy, sx], dim=-1)


def _rotate_half(x: Tensor) -> Tensor:
    a, b = x.chunk(2, dim=-1)
    return torch.cat([-b, a], dim=-1)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """x: (B, heads, T, d); cos/sin: (T, d) broadcast over batch and heads."""
    xy, xx = x.chunk(2, dim=-1)
    cy, cx = cos.chunk(2, dim=-1)
    sy, sx = sin.chunk(2, dim=-1)
    return torch.cat([xy * cy + _rotate_half(xy) * sy, xx * cx + _rotate_half(xx) * sx], dim=-1)
