"""DPT building blocks shared by DA3's DualDPT and VoxelTTO's trainable feature DPT.

* :class:`ResidualConvUnit`: x + conv(relu(conv(relu(x)))).
* :class:`FusionBlock` (RefineNet): optional lateral residual unit, residual unit, bilinear
  (align_corners) upsampling to a size or by 2, 1x1 output conv.
* :func:`make_projections` / :func:`make_resizers` / :func:`make_scratch`: the 1x1 token
  projections, the x4 / x2 / x1 / /2 resizers and the 3x3 stage adapters.
* :func:`uv_pos_embed`: DA3's sinusoidal UV embedding added to feature maps (scaled by 0.1).
* :func:`interpolate`: bilinear resize that splits huge batches (INT_MAX guard).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["ResidualConvUnit", "FusionBlock", "Permute", "make_projections", "make_resizers",
           "make_scratch", "uv_pos_embed", "interpolate", "activate"]

_INT_MAX = 1610612736


def interpolate(x: Tensor, size: tuple[int, int] | None = None, scale_factor: float | None = None,
                align_corners: bool = True) -> Tensor:
    """Bilinear resize of (B, C, h, w); batches over 2^30-ish elements are done in chunks."""
    if size is None:
        if scale_factor is None:
            raise ValueError("interpolate needs size or scale_factor")
        size = (int(x.shape[-2] * scale_factor), int(x.shape[-1] * scale_factor))
    size = (int(size[0]), int(size[1]))
    total = size[0] * size[1] * x.shape[0] * x.shape[1]
    if total > _INT_MAX:
        parts = torch.chunk(x, total // _INT_MAX + 1, dim=0)
        return torch.cat([F.interpolate(p, size=size, mode="bilinear", align_corners=align_corners)
                          for p in parts], dim=0)
    return F.interpolate(x, size=size, mode="bilinear", align_corners=align_corners)


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, 1, 1)
        self.conv2 = nn.Conv2d(features, features, 3, 1, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class FusionBlock(nn.Module):
    """xs[0]: top-down input; xs[1]: optional lateral input (B, F, h, w) -> (B, F, h', w')."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features) if has_residual else None
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1, 1, 0)

    def forward(self, *xs: Tensor, size: tuple[int, int] | None = None) -> Tensor:
        y = xs[0]
        if self.resConfUnit1 is not None and len(xs) > 1:
            y = y + self.resConfUnit1(xs[1])
        y = self.resConfUnit2(y)
        y = interpolate(y, size=size) if size is not None else interpolate(y, scale_factor=2)
        return self.out_conv(y)


class Permute(nn.Module):
    def __init__(self, dims: tuple[int, ...]) -> None:
        super().__init__()
        self.dims = dims

    def forward(self, x: Tensor) -> Tensor:
        return x.permute(*self.dims)


def make_projections(dim_in: int, out_channels: Sequence[int]) -> nn.ModuleList:
    return nn.ModuleList(nn.Conv2d(dim_in, oc, 1) for oc in out_channels)


def make_resizers(out_channels: Sequence[int]) -> nn.ModuleList:
    """x4, x2, x1, /2 relative to the patch grid."""
    c = out_channels
    return nn.ModuleList([
        nn.ConvTranspose2d(c[0], c[0], kernel_size=4, stride=4),
        nn.ConvTranspose2d(c[1], c[1], kernel_size=2, stride=2),
        nn.Identity(),
        nn.Conv2d(c[3], c[3], kernel_size=3, stride=2, padding=1),
    ])


def make_scratch(out_channels: Sequence[int], features: int) -> nn.Module:
    """Container with layer{1..4}_rn (bias-free 3x3 convs to ``features``); callers add the rest."""
    scratch = nn.Module()
    for i, c in enumerate(out_channels, start=1):
        setattr(scratch, f"layer{i}_rn", nn.Conv2d(c, features, 3, 1, 1, bias=False))
    return scratch


_UV_CACHE: dict = {}


def uv_pos_embed(channels: int, h: int, w: int, aspect: float, dtype=torch.float32, device=None,
                 ratio: float = 0.1) -> Tensor:
    """(channels, h, w) sinusoidal embedding of a UV grid normalised by the image diagonal."""
    key = (channels, h, w, float(aspect), dtype, str(device), ratio)
    if key in _UV_CACHE:
        return _UV_CACHE[key]
    diag = (aspect**2 + 1.0) ** 0.5
    span_x, span_y = aspect / diag, 1.0 / diag
    xs = torch.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, steps=w, dtype=dtype, device=device)
    ys = torch.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, steps=h, dtype=dtype, device=device)
    uu, vv = torch.meshgrid(xs, ys, indexing="xy")  # (h, w) each

    def sincos(d: int, p: Tensor) -> Tensor:
        omega = torch.arange(d // 2, dtype=torch.float32, device=device)
        omega /= d / 2.0
        omega = 1.0 / 100**omega
        ang = p.reshape(-1)[:, None] * omega[None]
        return torch.cat([torch.sin(ang), torch.cos(ang)], dim=1).float()

    emb = torch.cat([sincos(channels // 2, uu), sincos(channels // 2, vv)], dim=-1)
    out = (emb.view(h, w, channels) * ratio).permute(2, 0, 1).to(dtype)
    if len(_UV_CACHE) > 256:
        _UV_CACHE.clear()
    _UV_CACHE[key] = out
    return out


def activate(x: Tensor, kind: str) -> Tensor:
    if kind == "exp":
        return torch.exp(x)
    if kind == "expp1":
        return torch.exp(x) + 1
    if kind == "linear":
        return x
    raise ValueError(f"unknown activation {kind!r}")
