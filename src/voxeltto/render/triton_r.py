"""Fused Triton rasteriser for R mode (forward and backward), one program per 16 x 16 tile.

The projection (EWA, SH colours) stays in torch; the kernels composite the tile lists built by
:mod:`.tiles` exactly as :func:`.reference.rasterize_r` defines it. The backward walks each
pixel's list back to front, recovering the transmittance by division (alpha <= 0.99), and adds
the per-Gaussian sums of a tile with one atomic add per quantity. It runs on CUDA, and on the
CPU under ``TRITON_INTERPRET=1`` (how the tests hold it to the reference).
"""

from __future__ import annotations

import os

import torch
from torch import Tensor

from .project import ALPHA_MAX, ALPHA_MIN, T_MIN, ViewGaussians, ewa_project
from .tiles import TILE, box_r, tile_lists

try:
    import triton
    import triton.language as tl

    HAS_TRITON = True
except Exception:  # pragma: no cover - triton is optional
    HAS_TRITON = False

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"

__all__ = ["HAS_TRITON", "INTERPRET", "rasterize_r_triton"]

if HAS_TRITON:

    @triton.jit
    def _pair(gids, j, means2d, conic, opac, fx, fy):
        """Entry j's Gaussian k at the pixel centres (fx, fy): (k, dx, dy, conic a, b, c, opacity,
        power = -1/2 d^T conic d), the loads and the quadratic form both passes share."""
        k = tl.load(gids + j)
        dx = fx - tl.load(means2d + 2 * k)
        dy = fy - tl.load(means2d + 2 * k + 1)
        ca = tl.load(conic + 3 * k)
        cb = tl.load(conic + 3 * k + 1)
        cc = tl.load(conic + 3 * k + 2)
        power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
        return k, dx, dy, ca, cb, cc, tl.load(opac + k), power

    @triton.jit
    def _r_fwd(offsets, gids, means2d, conic, opac, color, zs, out_rgb, out_logt, out_depth, out_n, out_last,
               width, height, tiles_x, TILE_: tl.constexpr, BLOCK: tl.constexpr, A_MIN: tl.constexpr,
               A_MAX: tl.constexpr, TMIN: tl.constexpr):
        tid = tl.program_id(0)
        i = tl.arange(0, BLOCK)
        px = (tid % tiles_x) * TILE_ + i % TILE_
        py = (tid // tiles_x) * TILE_ + i // TILE_
        inside = (px < width) & (py < height)
        fx = px.to(tl.float32) + 0.5
        fy = py.to(tl.float32) + 0.5
        start = tl.load(offsets + tid)
        end = tl.load(offsets + tid + 1)
        T = tl.full((BLOCK,), 1.0, tl.float32)
        logt = tl.zeros((BLOCK,), tl.float32)
        r = tl.zeros((BLOCK,), tl.float32)
        g = tl.zeros((BLOCK,), tl.float32)
        b = tl.zeros((BLOCK,), tl.float32)
        d = tl.zeros((BLOCK,), tl.float32)
        n = tl.zeros((BLOCK,), tl.int32)
        last = tl.zeros((BLOCK,), tl.int32)
        done = inside == 0
        for j in range(start, end):
            k, dx, dy, ca, cb, cc, o, power = _pair(gids, j, means2d, conic, opac, fx, fy)
            alpha = tl.minimum(o * tl.exp(power), A_MAX)
            ok = (alpha >= A_MIN) & (power <= 0.0) & (done == 0)
            la = tl.log(1.0 - alpha)
            stop = ok & (logt + la < TMIN)
            done = done | stop
            ok = ok & (stop == 0)
            w = tl.where(ok, alpha * T, 0.0)
            r += w * tl.load(color + 3 * k)
            g += w * tl.load(color + 3 * k + 1)
            b += w * tl.load(color + 3 * k + 2)
            d += w * tl.load(zs + k)
            logt = tl.where(ok, logt + la, logt)
            T = tl.where(ok, T * (1.0 - alpha), T)
            n += ok.to(tl.int32)
            last = tl.where(ok, j - start + 1, last)
        pix = py * width + px
        tl.store(out_rgb + 3 * pix, r, mask=inside)
        tl.store(out_rgb + 3 * pix + 1, g, mask=inside)
        tl.store(out_rgb + 3 * pix + 2, b, mask=inside)
        tl.store(out_logt + pix, logt, mask=inside)
        tl.store(out_depth + pix, d, mask=inside)
        tl.store(out_n + pix, n, mask=inside)
        tl.store(out_last + pix, last, mask=inside)

    @triton.jit
    def _r_bwd(offsets, gids, means2d, conic, opac, color, zs, logt_final, last_idx, g_rgb, g_logt, g_depth,
               d_means2d, d_conic, d_opac, d_color, d_z, width, height, tiles_x, TILE_: tl.constexpr,
               BLOCK: tl.constexpr, A_MIN: tl.constexpr, A_MAX: tl.constexpr):
        tid = tl.program_id(0)
        i = tl.arange(0, BLOCK)
        px = (tid % tiles_x) * TILE_ + i % TILE_
        py = (tid // tiles_x) * TILE_ + i // TILE_
        inside = (px < width) & (py < height)
        pix = py * width + px
        fx = px.to(tl.float32) + 0.5
        fy = py.to(tl.float32) + 0.5
        start = tl.load(offsets + tid)
        end = tl.load(offsets + tid + 1)
        last = tl.load(last_idx + pix, mask=inside, other=0)
        T = tl.exp(tl.load(logt_final + pix, mask=inside, other=0.0))
        gr = tl.load(g_rgb + 3 * pix, mask=inside, other=0.0)
        gg = tl.load(g_rgb + 3 * pix + 1, mask=inside, other=0.0)
        gb = tl.load(g_rgb + 3 * pix + 2, mask=inside, other=0.0)
        gl = tl.load(g_logt + pix, mask=inside, other=0.0)
        gd = tl.load(g_depth + pix, mask=inside, other=0.0)
        # S: what the Gaussians behind the current one added (colour, depth)
        sr = tl.zeros((BLOCK,), tl.float32)
        sg = tl.zeros((BLOCK,), tl.float32)
        sb = tl.zeros((BLOCK,), tl.float32)
        sd = tl.zeros((BLOCK,), tl.float32)
        for jj in range(0, end - start):
            j = end - 1 - jj
            k, dx, dy, ca, cb, cc, o, power = _pair(gids, j, means2d, conic, opac, fx, fy)
            cr = tl.load(color + 3 * k)
            cg = tl.load(color + 3 * k + 1)
            cbl = tl.load(color + 3 * k + 2)
            z = tl.load(zs + k)
            e = tl.exp(power)
            raw = o * e
            alpha = tl.minimum(raw, A_MAX)
            ok = inside & (j - start < last) & (alpha >= A_MIN) & (power <= 0.0)
            inv = 1.0 / (1.0 - alpha)
            Tj = tl.where(ok, T * inv, T)  # transmittance in front of Gaussian j
            w = alpha * Tj
            g_alpha = (gr * (cr * Tj - sr * inv) + gg * (cg * Tj - sg * inv) + gb * (cbl * Tj - sb * inv)
                       + gd * (z * Tj - sd * inv) - gl * inv)
            g_alpha = tl.where(ok, g_alpha, 0.0)
            g_raw = tl.where(raw < A_MAX, g_alpha, 0.0)  # the 0.99 clamp has zero slope above
            g_pow = g_raw * raw
            tl.atomic_add(d_opac + k, tl.sum(g_raw * e, axis=0))
            tl.atomic_add(d_conic + 3 * k, tl.sum(-0.5 * g_pow * dx * dx, axis=0))
            tl.atomic_add(d_conic + 3 * k + 1, tl.sum(-g_pow * dx * dy, axis=0))
            tl.atomic_add(d_conic + 3 * k + 2, tl.sum(-0.5 * g_pow * dy * dy, axis=0))
            tl.atomic_add(d_means2d + 2 * k, tl.sum(g_pow * (ca * dx + cb * dy), axis=0))
            tl.atomic_add(d_means2d + 2 * k + 1, tl.sum(g_pow * (cc * dy + cb * dx), axis=0))
            wk = tl.where(ok, w, 0.0)
            tl.atomic_add(d_color + 3 * k, tl.sum(gr * wk, axis=0))
            tl.atomic_add(d_color + 3 * k + 1, tl.sum(gg * wk, axis=0))
            tl.atomic_add(d_color + 3 * k + 2, tl.sum(gb * wk, axis=0))
            tl.atomic_add(d_z + k, tl.sum(gd * wk, axis=0))
            sr += wk * cr
            sg += wk * cg
            sb += wk * cbl
            sd += wk * z
            T = Tj


def _launch_args(dtype):
    return dict(TILE_=TILE, BLOCK=TILE * TILE, A_MIN=ALPHA_MIN, A_MAX=ALPHA_MAX)


class _RasterR(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conic, opac, color, z, offsets, gids, width, height, tiles_x):
        dev = means2d.device
        hw = width * height
        f32 = dict(dtype=torch.float32, device=dev)
        args = [t.detach().float().contiguous() for t in (means2d, conic, opac, color, z)]
        rgb = torch.zeros(hw, 3, **f32)
        logt = torch.zeros(hw, **f32)
        depth = torch.zeros(hw, **f32)
        n = torch.zeros(hw, dtype=torch.int32, device=dev)
        last = torch.zeros(hw, dtype=torch.int32, device=dev)
        n_tiles = offsets.numel() - 1
        _r_fwd[(n_tiles,)](offsets, gids, *args, rgb, logt, depth, n, last, width, height, tiles_x,
                           TMIN=float(torch.log(torch.tensor(T_MIN))), **_launch_args(torch.float32))
        ctx.save_for_backward(*args, offsets, gids, logt, last)
        ctx.meta = (width, height, tiles_x, means2d.dtype)
        dt = means2d.dtype
        return rgb.to(dt), logt.to(dt), depth.to(dt), n.to(dt)

    @staticmethod
    def backward(ctx, g_rgb, g_logt, g_depth, g_n):
        means2d, conic, opac, color, z, offsets, gids, logt, last = ctx.saved_tensors
        width, height, tiles_x, dt = ctx.meta
        grads = [torch.zeros_like(t) for t in (means2d, conic, opac, color, z)]
        g_rgb = (torch.zeros(width * height, 3, device=means2d.device) if g_rgb is None else g_rgb).float()
        g_logt = (torch.zeros_like(logt) if g_logt is None else g_logt).float()
        g_depth = (torch.zeros_like(logt) if g_depth is None else g_depth).float()
        _r_bwd[(offsets.numel() - 1,)](offsets, gids, means2d, conic, opac, color, z, logt, last,
                                       g_rgb.contiguous(), g_logt.contiguous(), g_depth.contiguous(), *grads,
                                       width, height, tiles_x, **_launch_args(torch.float32))
        return tuple(gr.to(dt) for gr in grads) + (None,) * 5


def rasterize_r_triton(vg: ViewGaussians, K: Tensor, width: int, height: int) -> dict[str, Tensor]:
    """Same maps as :func:`.reference.rasterize_r`, from the fused kernels (float32 inside)."""
    if not HAS_TRITON:
        raise ValueError("impl='triton' needs the triton package")
    if vg.mean_c.device.type != "cuda" and not INTERPRET:
        raise ValueError("the Triton kernels need CUDA tensors, or TRITON_INTERPRET=1 on the CPU")
    means2d, cov2d, conic = ewa_project(vg.mean_c, vg.cov_c, K, width, height)
    boxes = box_r(means2d, cov2d, vg.opacity, vg.keep, width, height)
    order = torch.sort(vg.mean_c[:, 2].detach(), stable=True).indices
    lists = tile_lists(boxes, order, width, height)
    offsets = lists.offsets.to(torch.int32).contiguous()
    gids = lists.gids.to(torch.int32).contiguous()
    if gids.numel() == 0:
        gids = torch.zeros(1, dtype=torch.int32, device=offsets.device)
    rgb, logt, depth, n = _RasterR.apply(means2d, conic, vg.opacity, vg.color, vg.mean_c[:, 2], offsets, gids,
                                         width, height, lists.tiles_x)
    return {"rgb": rgb, "log_T": logt, "depth_expected": depth, "n_contrib": n}
