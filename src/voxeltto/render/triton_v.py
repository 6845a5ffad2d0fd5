"""Fused Triton kernels for the V-mode median depth (forward bisection and implicit backward).

One program per 16 x 16 tile; every pass walks the tile's Gaussian list and evaluates each ray
exactly (g = M d, q* = |g x M mu|^2 / |g|^2, t* = g.M mu / |g|^2), so nothing per pixel and
Gaussian is stored. The forward finds the bracket [t_near, max t* + 12 sigma] with T(inf) and
T(t_near) in one pass, then bisects a fixed number of times on log T - log 1/2 and ends with a
linear interpolation. The backward takes dT/dt at the median in one pass and, in a second, the
implicit-function gradient k dF/dtheta, k = g_t / max(-dF/dt, min_slope), chained to the
whitening M, M mu and opacity of every Gaussian (one atomic add per quantity and tile).
The colour stays with the reference (it needs a per-pixel sort). Checked against
:mod:`.reference` under ``TRITON_INTERPRET=1`` in the tests.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .project import ALPHA_MAX, ALPHA_MIN, ViewGaussians
from .tiles import TILE, box_v, tile_lists
from .triton_r import HAS_TRITON, INTERPRET

__all__ = ["median_v_triton"]

if HAS_TRITON:
    import triton
    import triton.language as tl

    @triton.jit
    def _ray(whiten, m0, k, dx, dy, dz):
        """Peak Mahalanobis^2 q, unit-ray t* and prec of Gaussian k for unit rays (dx, dy, dz)."""
        m00 = tl.load(whiten + 9 * k)
        m01 = tl.load(whiten + 9 * k + 1)
        m02 = tl.load(whiten + 9 * k + 2)
        m10 = tl.load(whiten + 9 * k + 3)
        m11 = tl.load(whiten + 9 * k + 4)
        m12 = tl.load(whiten + 9 * k + 5)
        m20 = tl.load(whiten + 9 * k + 6)
        m21 = tl.load(whiten + 9 * k + 7)
        m22 = tl.load(whiten + 9 * k + 8)
        a0 = tl.load(m0 + 3 * k)
        a1 = tl.load(m0 + 3 * k + 1)
        a2 = tl.load(m0 + 3 * k + 2)
        g0 = m00 * dx + m01 * dy + m02 * dz
        g1 = m10 * dx + m11 * dy + m12 * dz
        g2 = m20 * dx + m21 * dy + m22 * dz
        c0 = g1 * a2 - g2 * a1
        c1 = g2 * a0 - g0 * a2
        c2 = g0 * a1 - g1 * a0
        p = g0 * g0 + g1 * g1 + g2 * g2
        q = (c0 * c0 + c1 * c1 + c2 * c2) / p
        ts = (g0 * a0 + g1 * a1 + g2 * a2) / p
        return q, ts, p, g0, g1, g2, c0, c1, c2, a0, a1, a2

    @triton.jit
    def _kept_alpha(opac, k, q, A_MIN: tl.constexpr, A_MAX: tl.constexpr):
        """Gaussian k's alpha at the ray's peak, o exp(-q*/2) clamped to A_MAX; 0 below A_MIN."""
        alpha = tl.minimum(tl.load(opac + k) * tl.exp(-0.5 * q), A_MAX)
        return tl.where(alpha >= A_MIN, alpha, 0.0)

    @triton.jit
    def _logt_i(t, alpha, ts, p):
        u = t - ts
        G = alpha * tl.exp(-0.5 * p * u * u)
        lg = tl.log(1.0 - G)
        return tl.where(u > 0, tl.log(1.0 - alpha) - 0.5 * lg, 0.5 * lg)

    @triton.jit
    def _pixels(tid, tiles_x, width, height, fx, fy, cx, cy, TILE_: tl.constexpr, BLOCK: tl.constexpr):
        i = tl.arange(0, BLOCK)
        px = (tid % tiles_x) * TILE_ + i % TILE_
        py = (tid // tiles_x) * TILE_ + i // TILE_
        inside = (px < width) & (py < height)
        x = (px.to(tl.float32) + 0.5 - cx) / fx
        y = (py.to(tl.float32) + 0.5 - cy) / fy
        nrm = tl.sqrt(x * x + y * y + 1.0)
        return inside, py * width + px, x / nrm, y / nrm, 1.0 / nrm

    @triton.jit
    def _v_median_fwd(offsets, gids, whiten, m0, opac, out_t, out_valid, width, height, tiles_x, fx, fy, cx,
                      cy, near, ITERS: tl.constexpr, TILE_: tl.constexpr, BLOCK: tl.constexpr,
                      A_MIN: tl.constexpr, A_MAX: tl.constexpr, LOG_HALF: tl.constexpr, TAIL: tl.constexpr):
        tid = tl.program_id(0)
        inside, pix, dx, dy, dz = _pixels(tid, tiles_x, width, height, fx, fy, cx, cy, TILE_, BLOCK)
        start = tl.load(offsets + tid)
        end = tl.load(offsets + tid + 1)
        t_near = near / dz
        log_inf = tl.zeros((BLOCK,), tl.float32)
        f_near = tl.zeros((BLOCK,), tl.float32)
        hi = t_near
        for j in range(start, end):
            k = tl.load(gids + j)
            q, ts, p, g0, g1, g2, c0, c1, c2, a0, a1, a2 = _ray(whiten, m0, k, dx, dy, dz)
            alpha = _kept_alpha(opac, k, q, A_MIN, A_MAX)
            log_inf += tl.log(1.0 - alpha)
            f_near += _logt_i(t_near, alpha, ts, p)
            hi = tl.where(alpha > 0, tl.maximum(hi, ts + TAIL / tl.sqrt(p)), hi)
        valid = inside & (log_inf < LOG_HALF) & (f_near - LOG_HALF > 0)
        lo = t_near
        f_lo = f_near - LOG_HALF
        f_hi = log_inf - LOG_HALF
        for _ in range(ITERS):
            mid = 0.5 * (lo + hi)
            f = tl.zeros((BLOCK,), tl.float32)
            for j in range(start, end):
                k = tl.load(gids + j)
                q, ts, p, g0, g1, g2, c0, c1, c2, a0, a1, a2 = _ray(whiten, m0, k, dx, dy, dz)
                alpha = _kept_alpha(opac, k, q, A_MIN, A_MAX)
                f += _logt_i(mid, alpha, ts, p)
            f = f - LOG_HALF
            pos = f > 0
            lo = tl.where(pos, mid, lo)
            f_lo = tl.where(pos, f, f_lo)
            hi = tl.where(pos, hi, mid)
            f_hi = tl.where(pos, f_hi, f)
        den = f_lo - f_hi
        w = tl.where(den > 0, f_lo / tl.where(den > 0, den, 1.0), 0.5)
        w = tl.minimum(tl.maximum(w, 0.0), 1.0)
        t = tl.where(valid, lo + w * (hi - lo), 0.0)
        tl.store(out_t + pix, t, mask=inside)
        tl.store(out_valid + pix, valid.to(tl.int8), mask=inside)

    @triton.jit
    def _v_median_bwd(offsets, gids, whiten, m0, opac, med_t, valid_in, g_t, d_whiten, d_m0, d_opac, width,
                      height, tiles_x, fx, fy, cx, cy, min_slope, TILE_: tl.constexpr, BLOCK: tl.constexpr,
                      A_MIN: tl.constexpr, A_MAX: tl.constexpr):
        tid = tl.program_id(0)
        inside, pix, dx, dy, dz = _pixels(tid, tiles_x, width, height, fx, fy, cx, cy, TILE_, BLOCK)
        start = tl.load(offsets + tid)
        end = tl.load(offsets + tid + 1)
        t = tl.load(med_t + pix, mask=inside, other=0.0)
        ok = inside & (tl.load(valid_in + pix, mask=inside, other=0) != 0)
        gt = tl.where(ok, tl.load(g_t + pix, mask=inside, other=0.0), 0.0)
        slope = tl.zeros((BLOCK,), tl.float32)
        for j in range(start, end):
            k = tl.load(gids + j)
            q, ts, p, g0, g1, g2, c0, c1, c2, a0, a1, a2 = _ray(whiten, m0, k, dx, dy, dz)
            alpha = _kept_alpha(opac, k, q, A_MIN, A_MAX)
            u = t - ts
            G = alpha * tl.exp(-0.5 * p * u * u)
            slope += -0.5 * p * tl.abs(u) * G / (1.0 - G)
        kk = gt / tl.maximum(-slope, min_slope)
        for j in range(start, end):
            k = tl.load(gids + j)
            q, ts, p, g0, g1, g2, c0, c1, c2, a0, a1, a2 = _ray(whiten, m0, k, dx, dy, dz)
            o = tl.load(opac + k)
            e_q = tl.exp(-0.5 * q)
            raw = o * e_q
            alpha = tl.minimum(raw, A_MAX)
            kept = ok & (alpha >= A_MIN)
            u = t - ts
            e = tl.exp(-0.5 * p * u * u)
            G = alpha * e
            s = tl.where(u > 0, -0.5, 0.5)
            inv = 1.0 / (1.0 - G)
            l_alpha = -s * e * inv - tl.where(u > 0, 1.0, 0.0) / (1.0 - alpha)
            l_p = 0.5 * s * u * u * G * inv
            l_ts = -s * p * u * G * inv
            w = tl.where(kept, kk, 0.0)
            G_alpha = w * l_alpha
            G_raw = tl.where(raw < A_MAX, G_alpha, 0.0)
            G_q = -0.5 * G_raw * raw
            G_p = w * l_p
            G_t = w * l_ts
            # q = |c|^2 / p, c = g x m, p = |g|^2, t* = g.m / p
            vq = 2.0 * G_q / p
            v0 = vq * c0
            v1 = vq * c1
            v2 = vq * c2
            sp = 2.0 * (G_p - G_q * q / p) - 2.0 * G_t * ts / p
            gtp = G_t / p
            # dL/dg = m x v + sp g + (G_t / p) m ; dL/dm = v x g + (G_t / p) g
            dg0 = (a1 * v2 - a2 * v1) + sp * g0 + gtp * a0
            dg1 = (a2 * v0 - a0 * v2) + sp * g1 + gtp * a1
            dg2 = (a0 * v1 - a1 * v0) + sp * g2 + gtp * a2
            dm0 = (v1 * g2 - v2 * g1) + gtp * g0
            dm1 = (v2 * g0 - v0 * g2) + gtp * g1
            dm2 = (v0 * g1 - v1 * g0) + gtp * g2
            tl.atomic_add(d_opac + k, tl.sum(G_raw * e_q, axis=0))
            tl.atomic_add(d_m0 + 3 * k, tl.sum(dm0, axis=0))
            tl.atomic_add(d_m0 + 3 * k + 1, tl.sum(dm1, axis=0))
            tl.atomic_add(d_m0 + 3 * k + 2, tl.sum(dm2, axis=0))
            tl.atomic_add(d_whiten + 9 * k, tl.sum(dg0 * dx, axis=0))
            tl.atomic_add(d_whiten + 9 * k + 1, tl.sum(dg0 * dy, axis=0))
            tl.atomic_add(d_whiten + 9 * k + 2, tl.sum(dg0 * dz, axis=0))
            tl.atomic_add(d_whiten + 9 * k + 3, tl.sum(dg1 * dx, axis=0))
            tl.atomic_add(d_whiten + 9 * k + 4, tl.sum(dg1 * dy, axis=0))
            tl.atomic_add(d_whiten + 9 * k + 5, tl.sum(dg1 * dz, axis=0))
            tl.atomic_add(d_whiten + 9 * k + 6, tl.sum(dg2 * dx, axis=0))
            tl.atomic_add(d_whiten + 9 * k + 7, tl.sum(dg2 * dy, axis=0))
            tl.atomic_add(d_whiten + 9 * k + 8, tl.sum(dg2 * dz, axis=0))


def _consts():
    return dict(TILE_=TILE, BLOCK=TILE * TILE, A_MIN=ALPHA_MIN, A_MAX=ALPHA_MAX)


class _MedianV(torch.autograd.Function):
    @staticmethod
    def forward(ctx, whiten, m0, opac, offsets, gids, cam, near, iters, min_slope):
        width, height, tiles_x, fx, fy, cx, cy = cam
        dev = whiten.device
        args = [whiten.detach().float().reshape(-1, 9).contiguous(), m0.detach().float().contiguous(),
                opac.detach().float().contiguous()]
        t = torch.zeros(width * height, dtype=torch.float32, device=dev)
        valid = torch.zeros(width * height, dtype=torch.int8, device=dev)
        _v_median_fwd[(offsets.numel() - 1,)](offsets, gids, *args, t, valid, width, height, tiles_x, fx, fy,
                                              cx, cy, near, ITERS=iters, LOG_HALF=math.log(0.5), TAIL=12.0,
                                              **_consts())
        ctx.save_for_backward(*args, offsets, gids, t, valid)
        ctx.meta = (cam, min_slope, whiten.dtype, whiten.shape)
        ctx.mark_non_differentiable(valid)
        return t.to(whiten.dtype), valid.bool()

    @staticmethod
    def backward(ctx, g_t, g_valid):
        whiten, m0, opac, offsets, gids, t, valid = ctx.saved_tensors
        (width, height, tiles_x, fx, fy, cx, cy), min_slope, dt, shape = ctx.meta
        grads = [torch.zeros_like(x) for x in (whiten, m0, opac)]
        g_t = torch.zeros_like(t) if g_t is None else g_t.float().contiguous()
        _v_median_bwd[(offsets.numel() - 1,)](offsets, gids, whiten, m0, opac, t, valid, g_t, *grads, width,
                                              height, tiles_x, fx, fy, cx, cy, min_slope, **_consts())
        return (grads[0].reshape(shape).to(dt), grads[1].to(dt), grads[2].to(dt)) + (None,) * 6


def median_v_triton(vg: ViewGaussians, K: Tensor, width: int, height: int, near: float, *, iters: int = 40,
                    min_slope: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Flat (H*W,) median ray distance (0 where invalid) and valid mask from the fused kernels.

    Bisection only (``iters`` halvings of the guaranteed bracket); float32 inside.
    """
    if not HAS_TRITON:
        raise ValueError("impl='triton' needs the triton package")
    if vg.mean_c.device.type != "cuda" and not INTERPRET:
        raise ValueError("the Triton kernels need CUDA tensors, or TRITON_INTERPRET=1 on the CPU")
    boxes = box_v(vg.mean_c, vg.cov_c, vg.opacity, vg.keep, K, width, height)
    lists = tile_lists(boxes, torch.arange(len(vg.keep), device=vg.keep.device), width, height)
    offsets = lists.offsets.to(torch.int32).contiguous()
    gids = lists.gids.to(torch.int32).contiguous()
    if gids.numel() == 0:
        gids = torch.zeros(1, dtype=torch.int32, device=offsets.device)
    Kd = K.detach().double().cpu()
    cam = (width, height, lists.tiles_x, float(Kd[0, 0]), float(Kd[1, 1]), float(Kd[0, 2]), float(Kd[1, 2]))
    return _MedianV.apply(vg.whiten, vg.m0, vg.opacity, offsets, gids, cam, float(near), int(iters),
                          float(min_slope))
