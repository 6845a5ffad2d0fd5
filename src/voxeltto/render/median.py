"""Stochastic-solid transmittance along a ray and its median (T(t) = 0.5).

Per pixel (row) and Gaussian (column): peak alpha a_i = G_i(t_i*), precision along the ray
``prec`` (= 1/sigma_t^2) and peak distance t_i*. With u = t - t*, G = alpha exp(-prec u^2 / 2):

    log T_i(t) = 1/2 log(1 - G)                       (t <= t*)
               = log(1 - alpha) - 1/2 log(1 - G)      (t >  t*)

log T = sum_i log T_i is decreasing in t. The median is found inside a bracket [lo, hi] with
F(lo) > 0 > F(hi), F = log T - log 1/2, by bisection (optionally Newton-accelerated, every step
still kept inside the bracket); its gradient comes from the implicit function theorem,
dt/dtheta = -(dF/dtheta) / (dF/dt), with |dF/dt| clamped from below.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["log_transmittance", "median_depth", "MedianDepth", "LOG_HALF"]

LOG_HALF = math.log(0.5)
_PROBES = torch.tensor([-3.0, -1.5, -0.5, 0.5, 1.5, 3.0])


def log_transmittance(t: Tensor, alpha: Tensor, prec: Tensor, tstar: Tensor, *,
                      slope: bool = False) -> Tensor | tuple[Tensor, Tensor]:
    """log T(t) per row. t: (R,) or (R, S) sample distances; alpha, prec, tstar: (R, L).

    Returns (R,) / (R, S) and, with ``slope``, d log T / dt of the same shape.
    """
    squeeze = t.dim() == 1
    if squeeze:
        t = t[:, None]
    u = t[:, :, None] - tstar[:, None, :]  # (R, S, L)
    G = alpha[:, None, :] * torch.exp(-0.5 * prec[:, None, :] * u * u)
    lg = torch.log1p(-G)
    after = u > 0
    lt = torch.where(after, torch.log1p(-alpha)[:, None, :] - 0.5 * lg, 0.5 * lg).sum(-1)
    if not slope:
        return lt[:, 0] if squeeze else lt
    d = (-0.5 * prec[:, None, :] * u.abs() * G / (1.0 - G)).sum(-1)
    return (lt[:, 0], d[:, 0]) if squeeze else (lt, d)


def _grads_at(t: Tensor, alpha: Tensor, prec: Tensor, tstar: Tensor):
    """dF/dalpha, dF/dprec, dF/dtstar (R, L) and dF/dt (R,) at t (R,) (closed form)."""
    u = t[:, None] - tstar
    e = torch.exp(-0.5 * prec * u * u)
    G = alpha * e
    after = u > 0
    s = torch.where(after, torch.full_like(u, -0.5), torch.full_like(u, 0.5))
    inv = 1.0 / (1.0 - G)
    d_alpha = -s * e * inv - after.to(u.dtype) / (1.0 - alpha)
    d_prec = s * u * u * G * inv * 0.5
    d_tstar = -s * prec * u * G * inv
    d_t = (-d_tstar).sum(-1)
    return d_alpha, d_prec, d_tstar, d_t


@torch.no_grad()
def _solve(alpha: Tensor, prec: Tensor, tstar: Tensor, lo: Tensor, hi: Tensor, t0: Tensor | None,
           iters: int, newton: bool, probe_width: Tensor | None = None, f_lo: Tensor | None = None,
           f_hi: Tensor | None = None) -> Tensor:
    if f_lo is None:
        f_lo = log_transmittance(lo, alpha, prec, tstar) - LOG_HALF
    if f_hi is None:
        f_hi = log_transmittance(hi, alpha, prec, tstar) - LOG_HALF
    if not newton:
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            f = log_transmittance(mid, alpha, prec, tstar) - LOG_HALF
            pos = f > 0
            lo = torch.where(pos, mid, lo)
            f_lo = torch.where(pos, f, f_lo)
            hi = torch.where(pos, hi, mid)
            f_hi = torch.where(pos, f_hi, f)
        w = (f_lo / (f_lo - f_hi)).nan_to_num(0.5).clamp(0.0, 1.0)
        return lo + w * (hi - lo)
    if t0 is not None and probe_width is not None:
        # One pass of probes around the start (t0 +- a few sigma of the Gaussian there): by
        # monotonicity every probe tightens the bracket, usually to about one sigma.
        probes = t0[:, None] + probe_width[:, None] * _PROBES.to(t0)
        fp_ = log_transmittance(probes, alpha, prec, tstar) - LOG_HALF
        pos = fp_ > 0
        lo_p = torch.where(pos, probes, torch.full_like(probes, -math.inf)).amax(-1)
        hi_p = torch.where(pos, torch.full_like(probes, math.inf), probes).amin(-1)
        f_lo_p = torch.where(pos, fp_, torch.full_like(fp_, math.inf)).amin(-1)
        f_hi_p = torch.where(pos, torch.full_like(fp_, -math.inf), fp_).amax(-1)
        up = lo_p > lo
        lo, f_lo = torch.where(up, lo_p, lo), torch.where(up, f_lo_p, f_lo)
        dn = hi_p < hi
        hi, f_hi = torch.where(dn, hi_p, hi), torch.where(dn, f_hi_p, f_hi)
    # start from the secant point of the bracket; Newton steps are taken when they stay inside the
    # (shrinking) bracket, bisection otherwise
    w = (f_lo / (f_lo - f_hi)).nan_to_num(0.5).clamp(0.0, 1.0)
    t = lo + w * (hi - lo)
    for _ in range(iters):
        f, fp = log_transmittance(t, alpha, prec, tstar, slope=True)
        f = f - LOG_HALF
        pos = f > 0
        lo = torch.where(pos, t, lo)
        hi = torch.where(pos, hi, t)
        cand = t - f / fp.clamp_max(-1e-30)
        ok = (cand >= lo) & (cand <= hi) & torch.isfinite(cand)
        t = torch.where(ok, cand, 0.5 * (lo + hi))
    return t


class MedianDepth(torch.autograd.Function):
    """t (R,) with log T(t) = log 1/2; implicit-function gradients to alpha, prec, tstar."""

    @staticmethod
    def forward(ctx, alpha, prec, tstar, lo, hi, t0, probe_width, f_lo, f_hi, iters: int, newton: bool,
                min_slope: float):
        t = _solve(alpha.detach(), prec.detach(), tstar.detach(), lo, hi, t0, iters, newton, probe_width,
                   f_lo, f_hi)
        ctx.save_for_backward(alpha, prec, tstar, t)
        ctx.min_slope = min_slope
        return t

    @staticmethod
    def backward(ctx, grad_t):
        alpha, prec, tstar, t = ctx.saved_tensors
        d_alpha, d_prec, d_tstar, d_t = _grads_at(t, alpha, prec, tstar)
        # dF/dt < 0; the clamp keeps plateaus (flat T between Gaussians) from exploding.
        k = grad_t / (-d_t.clamp_max(-ctx.min_slope))
        k = k[:, None]
        return k * d_alpha, k * d_prec, k * d_tstar, None, None, None, None, None, None, None, None, None


def median_depth(alpha: Tensor, prec: Tensor, tstar: Tensor, lo: Tensor, hi: Tensor, *,
                 t0: Tensor | None = None, probe_width: Tensor | None = None, iters: int = 8,
                 newton: bool = True, min_slope: float = 1e-6, f_lo: Tensor | None = None,
                 f_hi: Tensor | None = None) -> Tensor:
    """Ray distance (R,) where T = 1/2, for rows whose bracket satisfies T(lo) > 1/2 > T(hi).

    alpha, prec, tstar: (R, L) (alpha = 0 marks padding); lo, hi: (R,); t0, probe_width: optional
    (R,) start and length scale of the probes that tighten the bracket (Newton-bisection only).
    ``newton=False`` is plain bisection (``iters`` halvings, then one linear interpolation).
    f_lo, f_hi: optional known log T - log 1/2 at lo and hi (saves two evaluations).
    """
    if iters < 0:
        raise ValueError(f"median_iters must be >= 0, got {iters}")
    return MedianDepth.apply(alpha, prec, tstar, lo.detach(), hi.detach(),
                             None if t0 is None else t0.detach(),
                             None if probe_width is None else probe_width.detach(),
                             None if f_lo is None else f_lo.detach(), None if f_hi is None else f_hi.detach(),
                             int(iters), bool(newton), float(min_slope))
