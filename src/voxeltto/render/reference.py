"""PyTorch reference rasterisers for both modes (CPU and CUDA), tile by tile.

Memory is bounded: the image is cut into 16 x 16 tiles, each tile holds only the Gaussians whose
conservative box touches it, and tiles are processed in chunks of at most ``chunk_elems``
(pixel, Gaussian) pairs (a tile with a very long list is split into pixel ranges). Under autograd
every chunk is checkpointed, so the saved state is per chunk too.

R (classic 3DGS): EWA splats sorted by camera z of the mean, one order per tile.
V (stochastic solid): exact ray evaluation per pixel (stable cross-product q*), compositing in
per-pixel t* order, median depth of the full transmittance product T(t) = prod T_i(t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .composite import composite
from .median import LOG_HALF, log_transmittance, median_depth
from .project import ALPHA_MAX, ALPHA_MIN, ViewGaussians, ewa_project
from .tiles import TILE, TileLists, box_r, box_v, tile_lists

__all__ = ["ReferenceOptions", "rasterize_r", "rasterize_v", "plan_chunks", "pixel_chunk"]

TAIL_SIGMAS = 12.0  # T_i(t* + 12 sigma_t) equals 1 - alpha_i to ~1e-31: the bracket's far end


@dataclass
class ReferenceOptions:
    chunk_elems: int = 1 << 20
    median_iters: int | None = None  # None: 8 (Newton-bisection) or 40 (bisection)
    median_newton: bool = True
    median_min_slope: float = 1e-6
    checkpoint: bool = True

    @property
    def iters(self) -> int:
        if self.median_iters is not None:
            return self.median_iters
        return 8 if self.median_newton else 40


def plan_chunks(counts: Tensor, budget: int, tile: int = TILE) -> list[tuple[Tensor, int, int]]:
    """Chunks (tile ids, first pixel, end pixel) with at most ``budget`` pixel x list pairs."""
    npix = tile * tile
    cnt, idx = torch.sort(counts.cpu(), descending=True, stable=True)
    cnt = cnt.tolist()
    chunks: list[tuple[Tensor, int, int]] = []
    i = 0
    while i < len(cnt):
        L = max(cnt[i], 1)
        if L * npix > budget:
            step = max(1, budget // L)
            for p0 in range(0, npix, step):
                chunks.append((idx[i:i + 1], p0, min(npix, p0 + step)))
            i += 1
            continue
        n = max(1, budget // (L * npix))
        chunks.append((idx[i:i + n], 0, npix))
        i += n
    return chunks


def pixel_chunk(tiles: Tensor, p0: int, p1: int, tiles_x: int, width: int, height: int,
                tile: int = TILE) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel x, y (T, P) long and flat image index (T, P) (-1 outside the image) of a chunk."""
    p = torch.arange(p0, p1, device=tiles.device)
    x = (tiles % tiles_x)[:, None] * tile + (p % tile)[None]
    y = (tiles // tiles_x)[:, None] * tile + (p // tile)[None]
    inside = (x < width) & (y < height)
    flat = torch.where(inside, y * width + x, torch.full_like(x, -1))
    return x, y, flat


def _gather_lists(lists: TileLists, tiles: Tensor) -> Tensor:
    """(T, Lmax) Gaussian ids of the tiles' lists, -1 padded."""
    start = lists.offsets[tiles]
    cnt = lists.offsets[tiles + 1] - start
    L = int(cnt.max()) if len(tiles) else 0
    j = torch.arange(L, device=tiles.device)
    pos = start[:, None] + j[None]
    ok = j[None] < cnt[:, None]
    g = lists.gids[pos.clamp_max(max(len(lists.gids) - 1, 0))] if len(lists.gids) else pos
    return torch.where(ok, g, torch.full_like(g, -1))


def _run(fn, args, use_ckpt: bool):
    if use_ckpt and torch.is_grad_enabled() and any(isinstance(a, Tensor) and a.requires_grad for a in args):
        return checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)


def _assemble(parts: list[Tensor], flats: list[Tensor], hw: int) -> Tensor:
    vals = torch.cat(parts, 0)
    flat = torch.cat(flats, 0)
    inside = flat >= 0
    out = vals.new_zeros((hw,) + vals.shape[1:])
    return out.index_copy(0, flat[inside], vals[inside])


# ------------------------------------------------------------------------------------------
# R
# ------------------------------------------------------------------------------------------
def _chunk_r(px: Tensor, py: Tensor, gidx: Tensor, means2d: Tensor, conic: Tensor, opacity: Tensor,
             color: Tensor, z: Tensor) -> Tensor:
    valid = gidx >= 0
    g = gidx.clamp_min(0)
    m = means2d[g]  # (T, L, 2)
    c = conic[g]
    dx = (px.to(m.dtype) + 0.5)[:, :, None] - m[:, None, :, 0]  # (T, P, L)
    dy = (py.to(m.dtype) + 0.5)[:, :, None] - m[:, None, :, 1]
    power = -0.5 * (c[:, None, :, 0] * dx * dx + c[:, None, :, 2] * dy * dy) - c[:, None, :, 1] * dx * dy
    alpha = (opacity[g][:, None, :] * torch.exp(power)).clamp_max(ALPHA_MAX)
    ok = valid[:, None, :] & (alpha >= ALPHA_MIN) & (power <= 0)
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    w, log_tf, used = composite(alpha)
    rgb = torch.einsum("tpl,tlc->tpc", w, color[g])
    depth = torch.einsum("tpl,tl->tp", w, z[g])
    n = used.sum(-1).to(w.dtype)
    out = torch.cat([rgb, log_tf[..., None], depth[..., None], n[..., None]], dim=-1)
    return out.reshape(-1, out.shape[-1])


def rasterize_r(vg: ViewGaussians, K: Tensor, width: int, height: int,
                opts: ReferenceOptions) -> dict[str, Tensor]:
    """Flat (H*W, ...) maps of one view in R mode: rgb (no background), log_T, depth_expected, n."""
    means2d, cov2d, conic = ewa_project(vg.mean_c, vg.cov_c, K, width, height)
    boxes = box_r(means2d, cov2d, vg.opacity, vg.keep, width, height)
    order = torch.sort(vg.mean_c[:, 2].detach(), stable=True).indices
    lists = tile_lists(boxes, order, width, height)
    z = vg.mean_c[:, 2]
    parts, flats = [], []
    for tiles, p0, p1 in plan_chunks(lists.counts, opts.chunk_elems):
        tiles = tiles.to(means2d.device)
        x, y, flat = pixel_chunk(tiles, p0, p1, lists.tiles_x, width, height)
        gidx = _gather_lists(lists, tiles)
        parts.append(_run(_chunk_r, (x, y, gidx, means2d, conic, vg.opacity, vg.color, z), opts.checkpoint))
        flats.append(flat.reshape(-1))
    out = _assemble(parts, flats, width * height)
    return {"rgb": out[:, :3], "log_T": out[:, 3], "depth_expected": out[:, 4], "n_contrib": out[:, 5]}


# ------------------------------------------------------------------------------------------
# V
# ------------------------------------------------------------------------------------------
def ray_peaks(dirs: Tensor, whiten: Tensor, m0: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Exact ray/Gaussian evaluation. dirs (T, P, 3) (any length, e.g. z = 1); whiten (T, L, 3, 3);
    m0 (T, L, 3).

    Returns q* (Mahalanobis^2 of the closest approach), t* (peak distance along the *unit* ray)
    and prec = d^T A d for the unit ray, each (T, P, L). q* = |M d x M mu|^2 / |M d|^2 avoids the
    cancellation of mu^T A mu - (d^T A mu)^2 / d^T A d for thin Gaussians. M d and M d x M mu
    are linear in d, so both come from one batched matmul each.
    """
    T, P, _ = dirs.shape
    L = whiten.shape[1]
    # component-major outputs (T, P, 3, L): the sums over components are then plain adds
    g = torch.bmm(dirs, whiten.permute(0, 3, 2, 1).reshape(T, 3, 3 * L)).view(T, P, 3, L)
    cols = whiten.transpose(-1, -2)  # (T, L, j, k): column j of M
    cm = torch.linalg.cross(cols, m0[:, :, None, :].expand_as(cols), dim=-1)  # (T, L, j, k)
    cr = torch.bmm(dirs, cm.permute(0, 2, 3, 1).reshape(T, 3, 3 * L)).view(T, P, 3, L)
    gm = torch.bmm(dirs, (cols @ m0[..., None])[..., 0].transpose(1, 2))  # (T, P, L)
    prec = g[:, :, 0] * g[:, :, 0] + g[:, :, 1] * g[:, :, 1] + g[:, :, 2] * g[:, :, 2]
    q = (cr[:, :, 0] * cr[:, :, 0] + cr[:, :, 1] * cr[:, :, 1] + cr[:, :, 2] * cr[:, :, 2]) / prec
    n2 = (dirs * dirs).sum(-1, keepdim=True)
    tstar = gm / prec * n2.sqrt()
    return q, tstar, prec / n2


def _chunk_v(dirs: Tensor, gidx: Tensor, whiten: Tensor, m0: Tensor, opacity: Tensor, color: Tensor,
             near: float, iters: int, newton: bool, min_slope: float, with_median: bool = True) -> Tensor:
    T, P = dirs.shape[:2]
    valid = gidx >= 0
    g = gidx.clamp_min(0)
    q, tstar, prec = ray_peaks(dirs, whiten[g], m0[g])  # (T, P, L)
    alpha = (opacity[g][:, None, :] * torch.exp(-0.5 * q)).clamp_max(ALPHA_MAX)
    kept = valid[:, None, :] & (alpha >= ALPHA_MIN)
    nk = int(kept.sum(-1).max()) if kept.numel() else 0
    key = torch.where(kept, tstar.detach(), torch.full_like(tstar, math.inf))
    if 4 * nk < key.shape[-1]:
        # only the nk nearest matter (non-kept keys are inf); a partial sort is much cheaper
        srt = torch.topk(key, nk, dim=-1, largest=False, sorted=True).indices
    else:
        srt = torch.sort(key, dim=-1, stable=True).indices[..., :nk]
    kept = torch.take_along_dim(kept, srt, -1)
    zero = torch.zeros((), dtype=alpha.dtype, device=alpha.device)
    alpha = torch.where(kept, torch.take_along_dim(alpha, srt, -1), zero)
    tstar = torch.where(kept, torch.take_along_dim(tstar, srt, -1), zero)
    prec = torch.where(kept, torch.take_along_dim(prec, srt, -1), zero + 1.0)
    gs = torch.take_along_dim(g[:, None, :].expand(T, P, -1), srt, -1)

    w, log_tf, used = composite(alpha)
    rgb = (w[..., None] * color[gs]).sum(-2)
    dz = dirs[..., 2] / dirs.norm(dim=-1)
    depth = (w * tstar).sum(-1) * dz
    n = used.sum(-1).to(w.dtype)

    # Median of the full product (all kept Gaussians, no termination).
    R = T * P
    a2, t2, p2 = alpha.reshape(R, nk), tstar.reshape(R, nk), prec.reshape(R, nk)
    t_near = (near / dz).reshape(R)
    la = torch.log1p(-a2.detach())
    f_inf = la.sum(-1) - LOG_HALF
    with torch.no_grad():
        f_near = log_transmittance(t_near, a2, p2, t2) - LOG_HALF
    ok = (f_inf < 0) & (f_near > 0)
    med = torch.zeros(R, dtype=alpha.dtype, device=alpha.device)
    rows = ok.nonzero()[:, 0]
    if len(rows) and with_median:
        a_v, t_v, p_v = a2[rows], t2[rows], p2[rows]
        with torch.no_grad():
            k_v = kept.reshape(R, nk)[rows]
            hi = torch.where(k_v, t_v + TAIL_SIGMAS / p_v.sqrt(), torch.full_like(t_v, -math.inf)).amax(-1)
            lo = t_near[rows]
            hi = torch.maximum(hi, lo)
            # Start at the Gaussian where the step transmittance (alphas in t* order) drops below 1/2.
            first = (torch.cumsum(la[rows], -1) >= LOG_HALF).sum(-1).clamp_max(nk - 1)
            t0 = t_v.gather(1, first[:, None])[:, 0]
            width = p_v.gather(1, first[:, None])[:, 0].rsqrt()
        # T(hi) equals T(inf) up to exp(-72) by construction of hi
        t_med = median_depth(a_v, p_v, t_v, lo, hi, t0=t0, probe_width=width, iters=iters, newton=newton,
                             min_slope=min_slope, f_lo=f_near[rows], f_hi=f_inf[rows])
        med = med.index_copy(0, rows, t_med)
    out = torch.cat([rgb.reshape(R, 3), log_tf.reshape(R, 1), depth.reshape(R, 1), n.reshape(R, 1),
                     med[:, None], ok.to(med.dtype)[:, None]], dim=-1)
    return out


def rasterize_v(vg: ViewGaussians, K: Tensor, width: int, height: int, near: float,
                opts: ReferenceOptions, with_median: bool = True) -> dict[str, Tensor]:
    """Flat (H*W, ...) maps of one view in V mode: rgb (no background), log_T, depth_expected (z of
    the composited peaks), n, median_t (ray distance, 0 where invalid; all 0 without
    ``with_median``), valid."""
    boxes = box_v(vg.mean_c, vg.cov_c, vg.opacity, vg.keep, K, width, height)
    order = torch.arange(len(vg.keep), device=vg.keep.device)
    lists = tile_lists(boxes, order, width, height)
    Kd = K.detach()
    parts, flats = [], []
    for tiles, p0, p1 in plan_chunks(lists.counts, opts.chunk_elems):
        tiles = tiles.to(Kd.device)
        x, y, flat = pixel_chunk(tiles, p0, p1, lists.tiles_x, width, height)
        gidx = _gather_lists(lists, tiles)
        dx = (x.to(Kd.dtype) + 0.5 - Kd[0, 2]) / Kd[0, 0]
        dy = (y.to(Kd.dtype) + 0.5 - Kd[1, 2]) / Kd[1, 1]
        d = torch.stack([dx, dy, torch.ones_like(dx)], -1)  # z = 1 rays; ray_peaks normalises
        args = (d, gidx, vg.whiten, vg.m0, vg.opacity, vg.color, float(near), opts.iters, opts.median_newton,
                opts.median_min_slope, with_median)
        parts.append(_run(_chunk_v, args, opts.checkpoint))
        flats.append(flat.reshape(-1))
    out = _assemble(parts, flats, width * height)
    return {"rgb": out[:, :3], "log_T": out[:, 3], "depth_expected": out[:, 4], "n_contrib": out[:, 5],
            "median_t": out[:, 6], "valid": out[:, 7] > 0.5}
