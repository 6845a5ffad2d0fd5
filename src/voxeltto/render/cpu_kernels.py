"""Numba kernels of both renderers for the CPU: the compiled twin of :mod:`.reference`.

Plain ``@njit`` functions on numpy arrays; the autograd glue lives in :mod:`.cpu`. Work is split
by 16 x 16 tiles (``prange``: one tile is one task, so every tile's arithmetic, and hence the
result, is the same for any thread count). Inside a tile the Gaussians of its list are scattered to
the pixels their conservative box covers (the same boxes that bin them into tiles, so nothing the
reference composites is left out), then each pixel runs its own list:

R (3DGS): the list in camera-z order of the means, alpha = o exp(power) of the EWA conic.
V (stochastic solid): per pair the exact ray evaluation (q*, t*, precision along the unit ray, the
cross-product form of ``reference.ray_peaks``), the kept pairs (alpha >= 1/255) sorted by t*
(stable), front-to-back compositing, and the median of the full product T(t) = prod_i T_i(t)
(``median.py`` has the formulas), solved in float64 by safeguarded Newton-bisection to
convergence rather than a fixed number of steps.

Compositing (both modes), with T_i = prod_{j<i} (1 - a_j) and w_i = a_i T_i over the composited
prefix (a pair whose inclusive transmittance would drop below T_MIN ends the pixel):

    dL/dc_i = w_i g_rgb,   dL/df_i = w_i g_f,
    dL/da_i = T_i (g . f_i) - (sum_{j>i} w_j (g . f_j) + g_logT) / (1 - a_i),

evaluated back to front with one running sum. The backward pass recomputes each pixel's list,
writes each pair's gradient into the slot of its tile-list entry (a tile owns a contiguous range
of entries, so no two threads write the same slot) and sums the entries per Gaussian column by
column in entry order: deterministic, whatever the number of threads. All per-pixel arithmetic
is float64; the outputs are cast back to the inputs' dtype by the caller.

Per-entry gradient layouts. R: 0-1 means2d, 2-4 conic (xx, xy, yy), 5 opacity, 6-8 colour,
9 camera z. V: 0-8 whitening matrix M (row-major), 9-11 m0 = M mu, 12 opacity, 13-15 colour.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .project import ALPHA_MAX, ALPHA_MIN, T_MIN

__all__ = ["r_forward", "r_backward", "v_forward", "v_backward", "reduce_entries", "N_GRAD_R", "N_GRAD_V"]

LOG_T_MIN = math.log(T_MIN)
LOG_HALF = math.log(0.5)
TAIL_SIGMAS = 12.0  # far end of the median's bracket (as the reference)
FAR_E2 = 80.0  # 1/2 prec u^2 beyond which a Gaussian's factor G < exp(-80): treated as 0
MAX_ITERS = 100
N_GRAD_R = 10
N_GRAD_V = 16


@njit(cache=True, nogil=True)
def _pixel_lists(t, offsets, gids, boxes, tiles_x, width, height, tile):
    """CSR of the tile's list entries per pixel (entries keep the list's order).

    Returns (starts (tile*tile + 1,), ents (pairs,)) with global entry indices."""
    npix = tile * tile
    ox = (t % tiles_x) * tile
    oy = (t // tiles_x) * tile
    xe = min(ox + tile, width) - 1
    ye = min(oy + tile, height) - 1
    starts = np.zeros(npix + 1, np.int64)
    e0, e1 = offsets[t], offsets[t + 1]
    for e in range(e0, e1):
        g = gids[e]
        x0, x1 = max(boxes[g, 0], ox), min(boxes[g, 1], xe)
        y0, y1 = max(boxes[g, 2], oy), min(boxes[g, 3], ye)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                starts[(y - oy) * tile + (x - ox) + 1] += 1
    for p in range(npix):
        starts[p + 1] += starts[p]
    fill = starts[:-1].copy()
    ents = np.empty(starts[npix], np.int64)
    for e in range(e0, e1):
        g = gids[e]
        x0, x1 = max(boxes[g, 0], ox), min(boxes[g, 1], xe)
        y0, y1 = max(boxes[g, 2], oy), min(boxes[g, 3], ye)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                p = (y - oy) * tile + (x - ox)
                ents[fill[p]] = e
                fill[p] += 1
    return starts, ents


# ------------------------------------------------------------------------------------------------
# R
# ------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _r_pair(px, py, g, means2d, conic, opacity):
    """(power, alpha, clamped, skip) of Gaussian g at pixel centre (px, py)."""
    dx = px - means2d[g, 0]
    dy = py - means2d[g, 1]
    power = -0.5 * (conic[g, 0] * dx * dx + conic[g, 2] * dy * dy) - conic[g, 1] * dx * dy
    if power > 0.0:
        return power, 0.0, False, True
    a = opacity[g] * math.exp(power)
    clamped = a > ALPHA_MAX
    if clamped:
        a = ALPHA_MAX
    return power, a, clamped, a < ALPHA_MIN


@njit(cache=True, parallel=True)
def r_forward(offsets, gids, boxes, means2d, conic, opacity, color, z, width, height, tiles_x, tile):
    """(H*W, 6) float64: rgb, log T_final, expected depth sum w z, n composited."""
    out = np.zeros((width * height, 6))
    n_tiles = len(offsets) - 1
    for t in prange(n_tiles):
        starts, ents = _pixel_lists(t, offsets, gids, boxes, tiles_x, width, height, tile)
        ox = (t % tiles_x) * tile
        oy = (t // tiles_x) * tile
        for p in range(tile * tile):
            x = ox + p % tile
            y = oy + p // tile
            if x >= width or y >= height:
                continue
            px, py = x + 0.5, y + 0.5
            log_t = 0.0
            r = gg = b = dep = 0.0
            n = 0
            for k in range(starts[p], starts[p + 1]):
                g = gids[ents[k]]
                power, a, clamped, skip = _r_pair(px, py, g, means2d, conic, opacity)
                if skip:
                    continue
                la = math.log1p(-a)
                if log_t + la < LOG_T_MIN:
                    break
                w = a * math.exp(log_t)
                r += w * color[g, 0]
                gg += w * color[g, 1]
                b += w * color[g, 2]
                dep += w * z[g]
                log_t += la
                n += 1
            i = y * width + x
            out[i, 0], out[i, 1], out[i, 2] = r, gg, b
            out[i, 3], out[i, 4], out[i, 5] = log_t, dep, n
    return out


@njit(cache=True, parallel=True)
def r_backward(offsets, gids, boxes, means2d, conic, opacity, color, z, grad, width, height, tiles_x, tile,
               buf):
    """Per-entry gradients into ``buf`` (P, N_GRAD_R); grad (H*W, 5): d rgb, d log T, d depth."""
    n_tiles = len(offsets) - 1
    for t in prange(n_tiles):
        starts, ents = _pixel_lists(t, offsets, gids, boxes, tiles_x, width, height, tile)
        ox = (t % tiles_x) * tile
        oy = (t // tiles_x) * tile
        cap = 0
        for p in range(tile * tile):
            cap = max(cap, starts[p + 1] - starts[p])
        s_e = np.empty(cap, np.int64)
        s_a = np.empty(cap)
        s_t = np.empty(cap)
        s_pw = np.empty(cap)
        s_cl = np.empty(cap, np.bool_)
        for p in range(tile * tile):
            x = ox + p % tile
            y = oy + p // tile
            if x >= width or y >= height:
                continue
            i = y * width + x
            gr, gg, gb, glt, gd = grad[i, 0], grad[i, 1], grad[i, 2], grad[i, 3], grad[i, 4]
            if gr == 0.0 and gg == 0.0 and gb == 0.0 and glt == 0.0 and gd == 0.0:
                continue
            px, py = x + 0.5, y + 0.5
            log_t = 0.0
            m = 0
            for k in range(starts[p], starts[p + 1]):
                e = ents[k]
                power, a, clamped, skip = _r_pair(px, py, gids[e], means2d, conic, opacity)
                if skip:
                    continue
                la = math.log1p(-a)
                if log_t + la < LOG_T_MIN:
                    break
                s_e[m], s_a[m], s_t[m], s_pw[m], s_cl[m] = e, a, math.exp(log_t), power, clamped
                log_t += la
                m += 1
            acc = 0.0
            for j in range(m - 1, -1, -1):
                e = s_e[j]
                g = gids[e]
                a, tr = s_a[j], s_t[j]
                w = a * tr
                fg = gr * color[g, 0] + gg * color[g, 1] + gb * color[g, 2] + gd * z[g]
                ga = tr * fg - (acc + glt) / (1.0 - a)
                acc += w * fg
                buf[e, 6] += w * gr
                buf[e, 7] += w * gg
                buf[e, 8] += w * gb
                buf[e, 9] += w * gd
                if s_cl[j]:
                    continue
                buf[e, 5] += ga * math.exp(s_pw[j])
                gp = ga * a
                dx = px - means2d[g, 0]
                dy = py - means2d[g, 1]
                buf[e, 0] += gp * (conic[g, 0] * dx + conic[g, 1] * dy)
                buf[e, 1] += gp * (conic[g, 2] * dy + conic[g, 1] * dx)
                buf[e, 2] += gp * (-0.5 * dx * dx)
                buf[e, 3] += gp * (-dx * dy)
                buf[e, 4] += gp * (-0.5 * dy * dy)


# ------------------------------------------------------------------------------------------------
# V
# ------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _v_pair(d0, d1, d2, g, whiten, m0):
    """(a = M d, q*, t*, prec) of Gaussian g on the unit ray d."""
    a0 = whiten[g, 0, 0] * d0 + whiten[g, 0, 1] * d1 + whiten[g, 0, 2] * d2
    a1 = whiten[g, 1, 0] * d0 + whiten[g, 1, 1] * d1 + whiten[g, 1, 2] * d2
    a2 = whiten[g, 2, 0] * d0 + whiten[g, 2, 1] * d1 + whiten[g, 2, 2] * d2
    m_0, m_1, m_2 = m0[g, 0], m0[g, 1], m0[g, 2]
    prec = a0 * a0 + a1 * a1 + a2 * a2
    c0 = a1 * m_2 - a2 * m_1
    c1 = a2 * m_0 - a0 * m_2
    c2 = a0 * m_1 - a1 * m_0
    q = (c0 * c0 + c1 * c1 + c2 * c2) / prec
    ts = (a0 * m_0 + a1 * m_1 + a2 * m_2) / prec
    return a0, a1, a2, q, ts, prec


@njit(cache=True, nogil=True)
def _v_list(p, starts, ents, gids, d0, d1, d2, whiten, m0, opacity, s_e, s_a, s_t, s_p, s_q, s_cl, key):
    """Kept pairs of pixel p, sorted by t* (stable); fills the scratch arrays, returns their count."""
    m = 0
    for k in range(starts[p], starts[p + 1]):
        e = ents[k]
        g = gids[e]
        a0, a1, a2, q, ts, prec = _v_pair(d0, d1, d2, g, whiten, m0)
        a = opacity[g] * math.exp(-0.5 * q)
        clamped = a > ALPHA_MAX
        if clamped:
            a = ALPHA_MAX
        if not (a >= ALPHA_MIN):
            continue
        s_e[m], s_a[m], s_t[m], s_p[m], s_q[m], s_cl[m] = e, a, ts, prec, q, clamped
        key[m] = ts
        m += 1
    if m > 1:
        order = np.argsort(key[:m], kind="mergesort")
        s_e[:m] = s_e[:m][order]
        s_a[:m] = s_a[:m][order]
        s_t[:m] = s_t[:m][order]
        s_p[:m] = s_p[:m][order]
        s_q[:m] = s_q[:m][order]
        s_cl[:m] = s_cl[:m][order]
    return m


@njit(cache=True, nogil=True)
def _log_t(t, m, s_a, s_t, s_p, s_la):
    """log T(t) and d log T / dt of the pixel's kept pairs."""
    f = 0.0
    fp = 0.0
    for i in range(m):
        u = t - s_t[i]
        e2 = 0.5 * s_p[i] * u * u
        if e2 > FAR_E2:
            if u > 0.0:
                f += s_la[i]
            continue
        G = s_a[i] * math.exp(-e2)
        lg = math.log1p(-G)
        if u > 0.0:
            f += s_la[i] - 0.5 * lg
        else:
            f += 0.5 * lg
        fp -= 0.5 * s_p[i] * abs(u) * G / (1.0 - G)
    return f, fp


@njit(cache=True, nogil=True)
def _median(m, s_a, s_t, s_p, s_la, t_near):
    """Ray distance where T = 1/2, or -1 when the bracket [t_near, far] does not hold the root."""
    f_inf = 0.0
    for i in range(m):
        f_inf += s_la[i]
    f_inf -= LOG_HALF
    if not (f_inf < 0.0):
        return -1.0
    lo = t_near
    f_lo = _log_t(lo, m, s_a, s_t, s_p, s_la)[0] - LOG_HALF
    if not (f_lo > 0.0):
        return -1.0
    # start at the pair where the step transmittance (alphas in t* order) drops below 1/2
    hi = lo
    cum = 0.0
    first = 0
    for i in range(m):
        hi = max(hi, s_t[i] + TAIL_SIGMAS / math.sqrt(s_p[i]))
        cum += s_la[i]
        if cum >= LOG_HALF:
            first += 1
    t = s_t[min(first, m - 1)]
    if not (lo < t < hi):
        t = 0.5 * (lo + hi)
    for _ in range(MAX_ITERS):
        f, fp = _log_t(t, m, s_a, s_t, s_p, s_la)
        f -= LOG_HALF
        if f > 0.0:
            lo = t
        elif f < 0.0:
            hi = t
        else:
            return t
        cand = t - f / min(fp, -1e-300)
        if not (lo < cand < hi):
            cand = 0.5 * (lo + hi)
        if abs(cand - t) <= 1e-15 * abs(t) or hi - lo <= 4e-16 * abs(hi):
            return cand
        t = cand
    return t


@njit(cache=True, parallel=True)
def v_forward(offsets, gids, boxes, whiten, m0, opacity, color, kvec, near, with_median, width, height,
              tiles_x, tile):
    """(H*W, 8) float64: rgb, log T, expected depth (z of the peaks), n, median t, valid."""
    out = np.zeros((width * height, 8))
    fx, fy, cx, cy = kvec[0], kvec[1], kvec[2], kvec[3]
    n_tiles = len(offsets) - 1
    for t in prange(n_tiles):
        starts, ents = _pixel_lists(t, offsets, gids, boxes, tiles_x, width, height, tile)
        ox = (t % tiles_x) * tile
        oy = (t // tiles_x) * tile
        cap = 0
        for p in range(tile * tile):
            cap = max(cap, starts[p + 1] - starts[p])
        s_e = np.empty(cap, np.int64)
        s_a = np.empty(cap)
        s_t = np.empty(cap)
        s_p = np.empty(cap)
        s_q = np.empty(cap)
        s_la = np.empty(cap)
        s_cl = np.empty(cap, np.bool_)
        key = np.empty(cap)
        for p in range(tile * tile):
            x = ox + p % tile
            y = oy + p // tile
            if x >= width or y >= height:
                continue
            r0 = (x + 0.5 - cx) / fx
            r1 = (y + 0.5 - cy) / fy
            nrm = math.sqrt(r0 * r0 + r1 * r1 + 1.0)
            d0, d1, d2 = r0 / nrm, r1 / nrm, 1.0 / nrm
            m = _v_list(p, starts, ents, gids, d0, d1, d2, whiten, m0, opacity, s_e, s_a, s_t, s_p, s_q, s_cl,
                        key)
            log_t = 0.0
            r = gg = b = dep = 0.0
            n = 0
            for j in range(m):
                a = s_a[j]
                la = math.log1p(-a)
                s_la[j] = la
                if n == j and log_t + la >= LOG_T_MIN:
                    g = gids[s_e[j]]
                    w = a * math.exp(log_t)
                    r += w * color[g, 0]
                    gg += w * color[g, 1]
                    b += w * color[g, 2]
                    dep += w * s_t[j]
                    log_t += la
                    n += 1
            i = y * width + x
            out[i, 0], out[i, 1], out[i, 2] = r, gg, b
            out[i, 3], out[i, 4], out[i, 5] = log_t, dep * d2, n
            if with_median and m > 0:
                tm = _median(m, s_a, s_t, s_p, s_la, near / d2)
                if tm >= 0.0:
                    out[i, 6] = tm
                    out[i, 7] = 1.0
    return out


@njit(cache=True, parallel=True)
def v_backward(offsets, gids, boxes, whiten, m0, opacity, color, kvec, median_t, valid, min_slope, grad,
               width, height, tiles_x, tile, buf):
    """Per-entry gradients into ``buf`` (P, N_GRAD_V); grad (H*W, 6): d rgb, d log T, d depth, d median t.

    median_t, valid (H*W,): the forward's solution (the implicit gradient is taken there)."""
    fx, fy, cx, cy = kvec[0], kvec[1], kvec[2], kvec[3]
    n_tiles = len(offsets) - 1
    for t in prange(n_tiles):
        starts, ents = _pixel_lists(t, offsets, gids, boxes, tiles_x, width, height, tile)
        ox = (t % tiles_x) * tile
        oy = (t // tiles_x) * tile
        cap = 0
        for p in range(tile * tile):
            cap = max(cap, starts[p + 1] - starts[p])
        s_e = np.empty(cap, np.int64)
        s_a = np.empty(cap)
        s_t = np.empty(cap)
        s_p = np.empty(cap)
        s_q = np.empty(cap)
        s_cl = np.empty(cap, np.bool_)
        key = np.empty(cap)
        s_tr = np.empty(cap)
        g_a = np.empty(cap)
        g_t = np.empty(cap)
        g_p = np.empty(cap)
        for p in range(tile * tile):
            x = ox + p % tile
            y = oy + p // tile
            if x >= width or y >= height:
                continue
            i = y * width + x
            gr, gg, gb, glt, gd = grad[i, 0], grad[i, 1], grad[i, 2], grad[i, 3], grad[i, 4]
            gm = grad[i, 5] if valid[i] else 0.0
            if gr == 0.0 and gg == 0.0 and gb == 0.0 and glt == 0.0 and gd == 0.0 and gm == 0.0:
                continue
            r0 = (x + 0.5 - cx) / fx
            r1 = (y + 0.5 - cy) / fy
            nrm = math.sqrt(r0 * r0 + r1 * r1 + 1.0)
            d0, d1, d2 = r0 / nrm, r1 / nrm, 1.0 / nrm
            m = _v_list(p, starts, ents, gids, d0, d1, d2, whiten, m0, opacity, s_e, s_a, s_t, s_p, s_q, s_cl,
                        key)
            # composited prefix
            log_t = 0.0
            n = 0
            for j in range(m):
                la = math.log1p(-s_a[j])
                if log_t + la < LOG_T_MIN:
                    break
                s_tr[j] = math.exp(log_t)
                log_t += la
                n += 1
            for j in range(m):
                g_a[j] = 0.0
                g_t[j] = 0.0
                g_p[j] = 0.0
            acc = 0.0
            for j in range(n - 1, -1, -1):
                e = s_e[j]
                g = gids[e]
                a, tr = s_a[j], s_tr[j]
                w = a * tr
                fg = gr * color[g, 0] + gg * color[g, 1] + gb * color[g, 2] + gd * s_t[j] * d2
                g_a[j] = tr * fg - (acc + glt) / (1.0 - a)
                g_t[j] = w * gd * d2
                acc += w * fg
                buf[e, 13] += w * gr
                buf[e, 14] += w * gg
                buf[e, 15] += w * gb
            if gm != 0.0 and m > 0:
                tm = median_t[i]
                dfdt = 0.0
                for j in range(m):
                    u = tm - s_t[j]
                    G = s_a[j] * math.exp(-0.5 * s_p[j] * u * u)
                    s = -0.5 if u > 0.0 else 0.5
                    dfdt += s * s_p[j] * u * G / (1.0 - G)
                k = gm / (-min(dfdt, -min_slope))
                for j in range(m):
                    u = tm - s_t[j]
                    ex = math.exp(-0.5 * s_p[j] * u * u)
                    G = s_a[j] * ex
                    after = u > 0.0
                    s = -0.5 if after else 0.5
                    inv = 1.0 / (1.0 - G)
                    da = -s * ex * inv
                    if after:
                        da -= 1.0 / (1.0 - s_a[j])
                    g_a[j] += k * da
                    g_p[j] += k * (s * u * u * G * inv * 0.5)
                    g_t[j] += k * (-s * s_p[j] * u * G * inv)
            for j in range(m):
                e = s_e[j]
                g = gids[e]
                gq = 0.0
                if not s_cl[j]:
                    ex = math.exp(-0.5 * s_q[j])
                    buf[e, 12] += g_a[j] * ex
                    gq = g_a[j] * opacity[g] * ex * -0.5
                gts, gpr = g_t[j], g_p[j]
                if gq == 0.0 and gts == 0.0 and gpr == 0.0:
                    continue
                a0, a1, a2, q, ts, prec = _v_pair(d0, d1, d2, g, whiten, m0)
                m_0, m_1, m_2 = m0[g, 0], m0[g, 1], m0[g, 2]
                c0 = a1 * m_2 - a2 * m_1
                c1 = a2 * m_0 - a0 * m_2
                c2 = a0 * m_1 - a1 * m_0
                sdot = a0 * m_0 + a1 * m_1 + a2 * m_2
                gpp = gpr - gq * q / prec - gts * sdot / (prec * prec)
                gs = gts / prec
                k2 = 2.0 * gq / prec
                gc0, gc1, gc2 = k2 * c0, k2 * c1, k2 * c2
                # g_a = 2 a g_p + m g_s + m x g_c ; g_m = a g_s + g_c x a
                ga0 = 2.0 * a0 * gpp + m_0 * gs + (m_1 * gc2 - m_2 * gc1)
                ga1 = 2.0 * a1 * gpp + m_1 * gs + (m_2 * gc0 - m_0 * gc2)
                ga2 = 2.0 * a2 * gpp + m_2 * gs + (m_0 * gc1 - m_1 * gc0)
                buf[e, 9] += a0 * gs + (gc1 * a2 - gc2 * a1)
                buf[e, 10] += a1 * gs + (gc2 * a0 - gc0 * a2)
                buf[e, 11] += a2 * gs + (gc0 * a1 - gc1 * a0)
                buf[e, 0] += ga0 * d0
                buf[e, 1] += ga0 * d1
                buf[e, 2] += ga0 * d2
                buf[e, 3] += ga1 * d0
                buf[e, 4] += ga1 * d1
                buf[e, 5] += ga1 * d2
                buf[e, 6] += ga2 * d0
                buf[e, 7] += ga2 * d1
                buf[e, 8] += ga2 * d2


@njit(cache=True, parallel=True)
def reduce_entries(buf, gids, n):
    """(n, C) float64 per-Gaussian sums of the per-entry rows, each column summed in entry order."""
    C = buf.shape[1]
    out = np.zeros((n, C))
    for c in prange(C):
        for e in range(buf.shape[0]):
            out[gids[e], c] += buf[e, c]
    return out
