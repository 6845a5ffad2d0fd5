"""V's per-pixel transmittance and median depth on the CPU: the products T(t) = prod_i T_i(t) of a
pixel's sorted pairs, the compositing prefix, and the median T(t_med) = 1/2 by safeguarded
Newton-bisection to convergence in float64, with its implicit-function backward
(:mod:`...median` states the formulas; :mod:`.v` calls these per pixel)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..median import LOG_HALF
from ..project import ALPHA_MAX, T_MIN
from ..reference import TAIL_SIGMAS

__all__ = ["FAR_E2", "LOG_P_FLOOR", "MAX_ITERS", "NEWTON_TOL", "P_FLOOR"]

FAR_E2 = 40.0  # 1/2 prec u^2 beyond which a Gaussian's factor G < exp(-40) = 4e-18: treated as 0
NEWTON_TOL = 1e-7  # a Newton step below this (relative) ends the solve (measured error ~1e-12)
P_FLOOR = 1e-300  # transmittance products are kept above this (log stays finite)
LOG_P_FLOOR = math.log(P_FLOOR)
MAX_ITERS = 100


@njit(cache=True, nogil=True, error_model="numpy")
def _products(m, sv, pr):
    """pr[i] = prod_{j<i} (1 - alpha_j) (i = 0..m), floored at P_FLOOR."""
    pr[0] = 1.0
    for i in range(m):
        pr[i + 1] = max(pr[i] * (1.0 - sv[1, i]), P_FLOOR)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _composited(m, pr):
    """The composited prefix: pairs until the next would drop T (the products pr) below T_MIN."""
    n = 0
    while n < m and pr[n + 1] >= T_MIN:
        n += 1
    return n


# fastmath for the loops that LLVM should vectorise (measured: it does not without "nnan", which
# the kept pairs satisfy: their alpha, t* and precision are finite); no "ninf", no "afn"
VEC = {"reassoc", "contract", "nsz", "arcp", "nnan"}
WINDOW_BLOCK = 64  # pairs per block of the window: 0.01^64 > 1e-128, no product can underflow


@njit(cache=True, nogil=True, error_model="numpy", fastmath=VEC, inline="always")
def _exp_neg(x):
    """exp(-x) for x in [0, FAR_E2] in plain arithmetic (so that a loop around it vectorises): the
    degree-13 Taylor polynomial of exp(-x/64), squared six times; relative error < 2e-12."""
    y = x * (-1.0 / 64.0)
    p = 1.0 / 6227020800.0
    p = p * y + 1.0 / 479001600.0
    p = p * y + 1.0 / 39916800.0
    p = p * y + 1.0 / 3628800.0
    p = p * y + 1.0 / 362880.0
    p = p * y + 1.0 / 40320.0
    p = p * y + 1.0 / 5040.0
    p = p * y + 1.0 / 720.0
    p = p * y + 1.0 / 120.0
    p = p * y + 1.0 / 24.0
    p = p * y + 1.0 / 6.0
    p = p * y + 0.5
    p = p * y + 1.0
    p = p * y + 1.0
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return p * p


@njit(cache=True, nogil=True, error_model="numpy", fastmath=VEC)
def _v_alphas(m, oa, q, ex):
    """alpha = min(o exp(-q*/2), ALPHA_MAX) in place of the opacities oa[:m], and into ex[:m] the
    factor exp(-q*/2) that the backward needs, or -1 where alpha is clamped (branch-free with the
    polynomial exp, so that LLVM vectorises it: libm's exp in the scalar pair loop was ~170 ms of
    its 550 ms at 518 px)."""
    for j in range(m):
        e = _exp_neg(0.5 * q[j])
        a = oa[j] * e
        ex[j] = -1.0 if a > ALPHA_MAX else e
        oa[j] = min(a, ALPHA_MAX)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=VEC)
def _window_block(t, ts, prec, alpha, i0, i1):
    """Products of 1 - G over the pairs i0..i1 whose peak is after t (pb) and before it (pa), and
    their sum of d log T / dt (branch-free; a pair beyond FAR_E2 gives G ~ 4e-18 alpha, 1 - G = 1)."""
    pa = 1.0
    pb = 1.0
    fp = 0.0
    for i in range(i0, i1):
        u = t - ts[i]
        e2 = min(0.5 * prec[i] * u * u, FAR_E2)
        G = alpha[i] * _exp_neg(e2)
        omg = 1.0 - G
        after = u > 0.0
        pa *= omg if after else 1.0
        pb *= 1.0 if after else omg
        fp -= 0.5 * prec[i] * abs(u) * G / omg
    return pa, pb, fp


@njit(cache=True, nogil=True, error_model="numpy")
def _log_t(t, m, sv, pr, reach):
    """log T(t) and d log T / dt of the pixel's kept pairs (sorted by t*).

    A pair with |t - t*| > its reach sqrt(2 FAR_E2 / prec) has G < exp(-FAR_E2): its factor is
    1 before its peak and 1 - alpha after it. With ``reach`` the largest of them, only the pairs
    with t* in [t - reach, t + reach] (two binary searches) are evaluated. The factors are
    (1 - alpha) / sqrt(1 - G) after the peak (t* < t) and sqrt(1 - G) before it, so

        T(t) = pr[s] sqrt(prod_before (1 - G) / prod_after (1 - G)),

    with s the number of pairs whose peak is before t (their 1 - alpha are the prefix product
    ``pr[s]``). The window runs in blocks of WINDOW_BLOCK pairs (:func:`_window_block`, vectorised),
    each block's products turned into logs."""
    ts = sv[2, :m]
    if t - reach <= ts[0] and t + reach >= ts[m - 1]:  # the usual case: the window holds every pair
        i0, i1 = 0, m
    else:
        i0 = np.searchsorted(ts, t - reach)
        i1 = np.searchsorted(ts, t + reach, side="right")
    split = np.searchsorted(ts, t)  # pairs with t* < t
    la = lb = 0.0
    fp = 0.0
    for b0 in range(i0, i1, WINDOW_BLOCK):
        pa, pb, f = _window_block(t, sv[2], sv[3], sv[1], b0, min(b0 + WINDOW_BLOCK, i1))
        la += math.log(pa)
        lb += math.log(pb)
        fp += f
    log_t = math.log(pr[split]) + 0.5 * (lb - la)
    return max(log_t, LOG_P_FLOOR), fp


@njit(cache=True, nogil=True, error_model="numpy", fastmath=VEC)
def _median_vjp(tm, gm, min_slope, m, ts, prec, alpha, g_a, g_p, g_t, ex):
    """Adds the median's implicit gradient gm dt/dtheta = -gm (dF/dtheta) / (dF/dt) at the root tm
    (|dF/dt| clamped below at min_slope) to the pairs' alpha, precision and t* gradients
    (``median.py`` has the formulas; branch-free loops, vectorised). ex: scratch of m values, the
    pairs' exp(-prec u^2 / 2) from the first loop for the second."""
    dfdt = 0.0
    for j in range(m):
        u = tm - ts[j]
        e = _exp_neg(min(0.5 * prec[j] * u * u, FAR_E2))
        ex[j] = e
        G = alpha[j] * e
        s = -0.5 if u > 0.0 else 0.5
        dfdt += s * prec[j] * u * G / (1.0 - G)
    kk = gm / (-min(dfdt, -min_slope))
    for j in range(m):
        u = tm - ts[j]
        G = alpha[j] * ex[j]
        after = u > 0.0
        s = -0.5 if after else 0.5
        inv = 1.0 / (1.0 - G)
        da = -s * ex[j] * inv - (1.0 / (1.0 - alpha[j]) if after else 0.0)
        g_a[j] += kk * da
        g_p[j] += kk * (s * u * u * G * inv * 0.5)
        g_t[j] += kk * (-s * prec[j] * u * G * inv)


@njit(cache=True, nogil=True, error_model="numpy")
def _median(m, sv, pr, t_near, bisect=0):
    """Ray distance where T = 1/2, or -1 when the bracket [t_near, far] does not hold the root.

    ``bisect`` > 0: that many bisection halvings of the bracket, then one linear interpolation
    (the paper's "fixed number of bisection iterations"; the reference's ``newton=False``);
    0: safeguarded Newton-bisection to convergence."""
    prec_min = sv[3, 0]
    for i in range(1, m):
        prec_min = min(prec_min, sv[3, i])
    reach = math.sqrt(2.0 * FAR_E2 / prec_min)
    f_inf = math.log(pr[m]) - LOG_HALF
    if not (f_inf < 0.0):
        return -1.0
    lo = t_near
    # T(t_near) > 1/2 is the bracket's other end; with every peak beyond reach of t_near, _log_t
    # would return exactly log 1 = 0 there (no window, no pair before t), so it is not evaluated
    f_lo = -LOG_HALF  # T(t_near) = 1 when every peak is beyond reach of t_near
    if not (lo + reach < sv[2, 0]):
        f_lo = _log_t(lo, m, sv, pr, reach)[0] - LOG_HALF
        if not (f_lo > 0.0):
            return -1.0
    # start at the pair where the step transmittance (alphas in t* order) drops below 1/2
    hi = lo
    first = 0
    for i in range(m):
        hi = max(hi, sv[2, i] + TAIL_SIGMAS / math.sqrt(sv[3, i]))
        if pr[i + 1] >= 0.5:
            first += 1
    if bisect > 0:
        f_hi = f_inf
        for _ in range(bisect):
            mid = 0.5 * (lo + hi)
            f = _log_t(mid, m, sv, pr, reach)[0] - LOG_HALF
            if f > 0.0:
                lo, f_lo = mid, f
            else:
                hi, f_hi = mid, f
        d = f_lo - f_hi
        w = f_lo / d if d > 0.0 else 0.5
        return lo + min(max(w, 0.0), 1.0) * (hi - lo)
    t = sv[2, min(first, m - 1)]
    if not (lo < t < hi):
        t = 0.5 * (lo + hi)
    for _ in range(MAX_ITERS):
        f, fp = _log_t(t, m, sv, pr, reach)
        f -= LOG_HALF
        if f > 0.0:
            lo = t
        elif f < 0.0:
            hi = t
        else:
            return t
        cand = t - f / min(fp, -1e-300)
        if lo < cand < hi:
            # Newton converges quadratically near the root: a step of relative size NEWTON_TOL leaves
            # an error of order NEWTON_TOL^2 relative (measured: 4e-13 on the gradcheck scene)
            if abs(cand - t) <= NEWTON_TOL * abs(t):
                return cand
        else:
            cand = 0.5 * (lo + hi)
            if hi - lo <= 4e-16 * abs(hi):
                return cand
        t = cand
    return t
