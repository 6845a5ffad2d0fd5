"""Conservative screen-space boxes and per-tile Gaussian lists.

A Gaussian enters a tile's list when its box touches the tile; the boxes are exact bounds of
the pixels where its alpha can reach 1/255 (plus a safety margin), so culling never changes an
image. Everything here is index bookkeeping without gradients.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .project import ALPHA_MIN

__all__ = ["TileLists", "box_r", "box_v", "tile_lists", "TILE"]

TILE = 16
_MARGIN_PX = 0.5  # pixels of slack on each side of every box (float32 rounding in the bound)


def _level(opacity: Tensor) -> Tensor:
    """Mahalanobis radius^2 inside which o exp(-r^2/2) >= 1/255, enlarged slightly for safety."""
    k = 2.0 * torch.log((opacity / ALPHA_MIN).clamp_min(1.0))
    return k * 1.001 + 1e-3


def _pixel_range(lo: Tensor, hi: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Pixel indices whose centres (i + 0.5) can lie in [lo, hi], clamped to the image."""
    lo = torch.nan_to_num(lo, nan=-1e9, posinf=1e9, neginf=-1e9).clamp(-1e9, 1e9)
    hi = torch.nan_to_num(hi, nan=1e9, posinf=1e9, neginf=-1e9).clamp(-1e9, 1e9)
    i0 = torch.floor(lo - 0.5 - _MARGIN_PX).clamp(0, size - 1).long()
    i1 = torch.ceil(hi - 0.5 + _MARGIN_PX).clamp(-1, size - 1).long()
    empty = (hi - 0.5 + _MARGIN_PX < 0) | (lo - 0.5 - _MARGIN_PX > size - 1)
    return i0, torch.where(empty, i0 - 1, i1)


@torch.no_grad()
def box_r(means2d: Tensor, cov2d: Tensor, opacity: Tensor, keep: Tensor, width: int,
          height: int) -> tuple[Tensor, ...]:
    """Pixel boxes (x0, x1, y0, y1) inclusive of 2D splats; x1 < x0 means empty.

    means2d (N, 2), cov2d (N, 2, 2) (dilated), opacity (N,), keep (N,) bool.
    """
    k = _level(opacity)
    ex = torch.sqrt(k * cov2d[:, 0, 0].clamp_min(0))
    ey = torch.sqrt(k * cov2d[:, 1, 1].clamp_min(0))
    x0, x1 = _pixel_range(means2d[:, 0] - ex, means2d[:, 0] + ex, width)
    y0, y1 = _pixel_range(means2d[:, 1] - ey, means2d[:, 1] + ey, height)
    x1 = torch.where(keep, x1, x0 - 1)
    return x0, x1, y0, y1


@torch.no_grad()
def box_v(mean_c: Tensor, cov_c: Tensor, opacity: Tensor, keep: Tensor, K: Tensor, width: int,
          height: int) -> tuple[Tensor, ...]:
    """Pixel boxes of the lines through the camera centre that meet a Gaussian's 1/255 ellipsoid.

    The tangent planes through the centre of the ellipsoid {x: (x-mu)^T (k Sigma)^-1 (x-mu) <= 1}
    are the planes n with n^T (k Sigma - mu mu^T) n = 0; the vertical image line x = c is the
    plane n = (1, 0, -c), which gives a quadratic in c whose roots bound the silhouette. When
    the ellipsoid reaches the plane z = 0 the silhouette is unbounded: the box is the image,
    unless the ellipsoid's axis-aligned bounding box lies wholly outside one side plane of the
    view frustum (x = u z through the image's left or right edge, likewise for y, widened by the
    same pixel margin), e.g. floor and ceiling Gaussians level with the camera: then it is empty.
    Computed in float64 (a handful of numbers per Gaussian).
    """
    dt = torch.float64
    mu = mean_c.to(dt)
    lev = _level(opacity).to(dt)
    C = lev[:, None, None] * cov_c.to(dt) - mu[:, :, None] * mu[:, None, :]
    c33 = C[:, 2, 2]
    bounded = c33 < 0
    c33s = torch.where(bounded, c33, -torch.ones_like(c33))
    K = K.to(dt)

    def roots(c11: Tensor, c13: Tensor) -> tuple[Tensor, Tensor]:
        disc = (c13 * c13 - c11 * c33s).clamp_min(0).sqrt()
        r1 = (c13 + disc) / c33s
        r2 = (c13 - disc) / c33s
        return torch.minimum(r1, r2), torch.maximum(r1, r2)

    ux0, ux1 = roots(C[:, 0, 0], C[:, 0, 2])
    uy0, uy1 = roots(C[:, 1, 1], C[:, 1, 2])
    big = torch.full_like(ux0, 1e9)
    px0 = torch.where(bounded, K[0, 0] * ux0 + K[0, 2], -big)
    px1 = torch.where(bounded, K[0, 0] * ux1 + K[0, 2], big)
    py0 = torch.where(bounded, K[1, 1] * uy0 + K[1, 2], -big)
    py1 = torch.where(bounded, K[1, 1] * uy1 + K[1, 2], big)
    x0, x1 = _pixel_range(px0, px1, width)
    y0, y1 = _pixel_range(py0, py1, height)
    # unbounded silhouettes: cull when the bounding box is outside a side plane of the frustum
    ext = (lev[:, None] * torch.diagonal(cov_c.to(dt), dim1=-2, dim2=-1).clamp_min(0)).sqrt()
    lo_b, hi_b = mu - ext, mu + ext
    outside = torch.zeros_like(bounded)
    for axis, size in ((0, width), (1, height)):
        f, c = K[axis, axis], K[axis, 2]
        for u, sign in (((size + _MARGIN_PX - c) / f, 1.0), ((-_MARGIN_PX - c) / f, -1.0)):
            # the half-space beyond this edge: sign (x - u z) > 0; the box is in it when its minimum
            # of sign (x - u z) over the box corners is positive
            nx, nz = sign, -sign * u
            m = torch.minimum(nx * lo_b[:, axis], nx * hi_b[:, axis]) + torch.minimum(nz * lo_b[:, 2],
                                                                                       nz * hi_b[:, 2])
            outside = outside | (m > 0)
    x1 = torch.where(keep & (bounded | ~outside), x1, x0 - 1)
    return x0, x1, y0, y1


@dataclass
class TileLists:
    """Gaussian ids per tile: tile t holds ``gids[offsets[t]:offsets[t+1]]`` (in ``order``).

    offsets: (n_tiles + 1,) long; gids: (P,) long; tiles_x, tiles_y: grid size.
    """

    offsets: Tensor
    gids: Tensor
    tiles_x: int
    tiles_y: int

    @property
    def counts(self) -> Tensor:
        return self.offsets[1:] - self.offsets[:-1]


@torch.no_grad()
def tile_lists(boxes: tuple[Tensor, ...], order: Tensor, width: int, height: int,
               tile: int = TILE) -> TileLists:
    """Per-tile lists from pixel boxes (x0, x1, y0, y1); ``order`` (N,) long lists the Gaussians in
    the order the lists should keep (e.g. front to back)."""
    x0, x1, y0, y1 = (b[order] for b in boxes)
    dev = x0.device
    ntx, nty = math.ceil(width / tile), math.ceil(height / tile)
    ok = (x1 >= x0) & (y1 >= y0)
    tx0, tx1 = x0 // tile, x1 // tile
    ty0, ty1 = y0 // tile, y1 // tile
    wx = torch.where(ok, tx1 - tx0 + 1, torch.zeros_like(tx0))
    wy = torch.where(ok, ty1 - ty0 + 1, torch.zeros_like(ty0))
    counts = wx * wy
    total = int(counts.sum())
    rep = torch.repeat_interleave(torch.arange(len(order), device=dev), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(total, device=dev) - start[rep]
    wxr = wx[rep]
    tid = (ty0[rep] + local // wxr) * ntx + (tx0[rep] + local % wxr)
    tid_sorted, perm = torch.sort(tid, stable=True)
    gids = order[rep[perm]]
    per_tile = torch.bincount(tid_sorted, minlength=ntx * nty)
    offsets = torch.zeros(ntx * nty + 1, dtype=torch.long, device=dev)
    offsets[1:] = torch.cumsum(per_tile, 0)
    return TileLists(offsets, gids, ntx, nty)
