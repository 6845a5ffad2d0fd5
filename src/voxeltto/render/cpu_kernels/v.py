"""The V (stochastic solid) pixel kernels: the exact ray evaluation, the per-pixel sort, the
compositing, the median depth and the backward, from the pairs or from the saved sorted pairs.

Per tile, the candidate pairs are evaluated Gaussian-major (each Gaussian's M, m0 read once and
applied to the rays of its span) into per-pixel slots in list order; every pixel then sorts its
kept pairs by t*. (The t* order of the many Gaussians that overlap at a surface point changes
from pixel to pixel: measured on a head-like scene, half of the pairs are inverted against the
order on the tile's centre ray, so no presorting helps.)
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .rows import V_LEVEL, V_M, V_M0, V_OPACITY, V_RGB
from .tiles import _clip_box, _sort_keys, _tile_box
from .v_median import _composited, _median, _median_vjp, _products, _v_alphas

__all__ = ["N_GRAD_V", "SAVED_MAX_BYTES", "v_backward", "v_backward_saved", "v_forward",
           "v_saved_layout"]

SPAN_EPS_PX = 1e-3  # slack of the per-row silhouette spans (rounding in the quadratic's roots)
N_GRAD_V = 16


@njit(cache=True, nogil=True, error_model="numpy")
def _row_span(g, y, x0, x1, conics, kspan):
    """Pixels x in [x0, x1] of row y whose centres can lie inside Gaussian g's silhouette conic.

    conics[g] = (flag, a, b, c, d, e, f): inside where a u^2 + 2b uv + c v^2 + 2d u + 2e v + f <= 0,
    (u, v) = ((px - k2) / k0, (py - k3) / k1) at the pixel centre (px, py). On a row with a > 0 the
    inside is one interval of u; without a flag or with a <= 0 the row keeps the box's range."""
    if conics[g, 0] == 0.0:
        return x0, x1
    a = conics[g, 1]
    if not (a > 0.0):
        return x0, x1
    v = (y + 0.5 - kspan[3]) / kspan[1]
    bq = conics[g, 2] * v + conics[g, 4]
    cq = (conics[g, 3] * v + 2.0 * conics[g, 5]) * v + conics[g, 6]
    disc = bq * bq - a * cq
    if disc < 0.0:
        return x0, x0 - 1
    r = math.sqrt(disc)
    lo = ((-bq - r) / a) * kspan[0] + kspan[2]
    hi = ((-bq + r) / a) * kspan[0] + kspan[2]
    eps = SPAN_EPS_PX + 1e-9 * max(abs(lo), abs(hi))
    if not (lo - 0.5 - eps < 2e9 and hi - 0.5 + eps > -2e9):
        return x0, x0 - 1
    return max(x0, int(math.ceil(lo - 0.5 - eps))), min(x1, int(math.floor(hi - 0.5 + eps)))


@njit(cache=True, nogil=True, error_model="numpy")
def _v_pair(d0, d1, d2, g, rows):
    """(a = M d, c = a x m0) of Gaussian g on the unit ray d."""
    a0 = rows[g, V_M] * d0 + rows[g, V_M + 1] * d1 + rows[g, V_M + 2] * d2
    a1 = rows[g, V_M + 3] * d0 + rows[g, V_M + 4] * d1 + rows[g, V_M + 5] * d2
    a2 = rows[g, V_M + 6] * d0 + rows[g, V_M + 7] * d1 + rows[g, V_M + 8] * d2
    m_0, m_1, m_2 = rows[g, V_M0], rows[g, V_M0 + 1], rows[g, V_M0 + 2]
    c0 = a1 * m_2 - a2 * m_1
    c1 = a2 * m_0 - a0 * m_2
    c2 = a0 * m_1 - a1 * m_0
    return a0, a1, a2, c0, c1, c2


@njit(cache=True, nogil=True, error_model="numpy")
def _unit_ray(x, y, kvec):
    r0 = (x + 0.5 - kvec[2]) / kvec[0]
    r1 = (y + 0.5 - kvec[3]) / kvec[1]
    nrm = math.sqrt(r0 * r0 + r1 * r1 + 1.0)
    return r0 / nrm, r1 / nrm, 1.0 / nrm


@njit(cache=True, nogil=True, error_model="numpy")
def _v_tile(t, offsets, gids, boxes, conics, kvec, rows, tiles_x, width, height, tile):
    """The kept pairs of tile t, per pixel in list order.

    Returns rays (tile*tile, 3) unit ray directions, starts (tile*tile + 1,) the first slot of
    each pixel, kept (tile*tile,) its kept count, and sc (slots, 6): local entry index, opacity,
    t*, prec, q*, -1 of each kept pair (q* = |M d x M mu|^2 / |M d|^2, t* = (M d . M mu) / |M d|^2,
    precision |M d|^2 on the unit ray d; :func:`_v_sorted` turns opacity and -1 into alpha and
    exp(-q*/2)). A pair is kept when q* <= level, i.e. when its alpha o exp(-q*/2) reaches
    ALPHA_MIN; its ray must pass the silhouette conic (:func:`_row_span`) first."""
    npix = tile * tile
    ox, oy, xe, ye = _tile_box(t, tiles_x, width, height, tile)
    e0, e1 = offsets[t], offsets[t + 1]
    rays = np.zeros((npix, 3))
    for y in range(oy, ye + 1):
        for x in range(ox, xe + 1):
            p = (y - oy) * tile + (x - ox)
            rays[p, 0], rays[p, 1], rays[p, 2] = _unit_ray(x, y, kvec)
    starts = np.zeros(npix + 1, np.int64)
    span = np.empty((e1 - e0, tile, 2), np.int32)  # per entry and tile row: first, last pixel x
    for k in range(e1 - e0):
        g = gids[e0 + k]
        x0, x1, y0, y1 = _clip_box(g, boxes, ox, oy, xe, ye)
        for y in range(y0, y1 + 1):
            xa, xb = _row_span(g, y, x0, x1, conics, kvec)
            span[k, y - oy, 0], span[k, y - oy, 1] = xa, xb
            base = (y - oy) * tile - ox + 1
            for x in range(xa, xb + 1):
                starts[base + x] += 1
    for p in range(npix):
        starts[p + 1] += starts[p]
    kept = np.zeros(npix, np.int64)
    sc = np.empty((starts[npix], 6))  # a pair per row: its six values in one cache line
    for k in range(e1 - e0):
        g = gids[e0 + k]
        _, _, y0, y1 = _clip_box(g, boxes, ox, oy, xe, ye)
        m00, m01, m02 = rows[g, V_M], rows[g, V_M + 1], rows[g, V_M + 2]
        m10, m11, m12 = rows[g, V_M + 3], rows[g, V_M + 4], rows[g, V_M + 5]
        m20, m21, m22 = rows[g, V_M + 6], rows[g, V_M + 7], rows[g, V_M + 8]
        m_0, m_1, m_2 = rows[g, V_M0], rows[g, V_M0 + 1], rows[g, V_M0 + 2]
        o, lev = rows[g, V_OPACITY], rows[g, V_LEVEL]
        for y in range(y0, y1 + 1):
            base = (y - oy) * tile - ox
            for x in range(span[k, y - oy, 0], span[k, y - oy, 1] + 1):
                p = base + x
                d0, d1, d2 = rays[p, 0], rays[p, 1], rays[p, 2]
                a0 = m00 * d0 + m01 * d1 + m02 * d2
                a1 = m10 * d0 + m11 * d1 + m12 * d2
                a2 = m20 * d0 + m21 * d1 + m22 * d2
                c0 = a1 * m_2 - a2 * m_1
                c1 = a2 * m_0 - a0 * m_2
                c2 = a0 * m_1 - a1 * m_0
                prec = a0 * a0 + a1 * a1 + a2 * a2
                cc = c0 * c0 + c1 * c1 + c2 * c2
                if not (cc <= lev * prec):  # q* > level: alpha = o exp(-q*/2) < ALPHA_MIN
                    continue
                j = starts[p] + kept[p]
                kept[p] += 1
                # the opacity for now: _v_alphas turns it into alpha per pixel, in a vectorised loop
                sc[j, 0], sc[j, 1], sc[j, 3], sc[j, 4], sc[j, 5] = k, o, prec, cc / prec, -1.0
                sc[j, 2] = (a0 * m_0 + a1 * m_1 + a2 * m_2) / prec
    return rays, starts, kept, sc


@njit(cache=True, nogil=True, error_model="numpy")
def _v_sorted(p, starts, kept, sc, sv, perm, key, tkey, tidx, cnt):
    """Pixel p's kept pairs sorted by t* (stable) into sv[:, :m], with their alphas and exp(-q*/2)
    (-1 where alpha is clamped) in rows 1 and 5 (:func:`_v_alphas`); returns m."""
    m = kept[p]
    j0 = starts[p]
    for j in range(m):
        perm[j] = j0 + j
        key[j] = sc[j0 + j, 2]
    _sort_keys(key, perm, tkey, tidx, cnt, m)
    for j in range(m):
        src = perm[j]
        for r in range(6):
            sv[r, j] = sc[src, r]
    _v_alphas(m, sv[1], sv[4], sv[5])
    return m


@njit(cache=True, nogil=True, error_model="numpy")
def _v_scratch(kept):
    """Per-pixel scratch of a tile: sorted pairs (6, cap), slot order, keys and the sort's buffers,
    transmittance prefix products (cap + 1,), the sort's bucket counts (cap + 1,)."""
    cap = 0
    for p in range(len(kept)):
        cap = max(cap, kept[p])
    return (np.empty((6, cap)), np.empty(cap, np.int64), np.empty(cap), np.empty(cap),
            np.empty(cap, np.int64), np.empty(cap + 1), np.empty(cap + 1, np.int64))


def v_forward(offsets, gids, boxes, conics, rows, kvec, near, with_median, width, height, tiles_x, tile,
              n_tasks, saved=None, bisect=0):
    """(H*W, 8) float64: rgb, log T, expected depth (z of the peaks), n, median t, valid.

    ``saved``: a :func:`v_saved_layout` to fill with every pixel's sorted pairs for the backward;
    ``bisect``: the median's fixed bisection steps (0: Newton-bisection to convergence)."""
    out = np.zeros((width * height, 8))
    _v_forward_into(offsets, gids, boxes, conics, rows, kvec, near, with_median, width, height, tiles_x, tile,
                    n_tasks, int(bisect), out, saved is not None, *(_NO_SAVE if saved is None else saved))
    return out


# The forward's sorted pairs, kept for the backward (:func:`v_saved_layout`): per pair its local
# entry index, t*, precision and q* (the backward recomputes alpha and exp(-q*/2) from q* with the
# forward's own vectorised loop), so the backward needs neither the pair evaluation nor the sort
# (about half of its time). Each prange task writes its tiles' pairs one after the other into its own
# region, sized by the box pixels of its tiles (an upper bound of their kept pairs): the unwritten
# tail of a region is never touched, so the memory used is that of the kept pairs.
SAVED_FIELDS = 4
SAVED_MAX_BYTES = 1 << 30  # all views' live regions together (virtual size); beyond, the backward recomputes
_NO_SAVE = (np.zeros((1, SAVED_FIELDS)), np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int32))


@njit(cache=True, parallel=True, error_model="numpy")
def _box_pixels(offsets, gids, boxes, width, height, tiles_x, tile):
    """Per tile, the pixels of its entries' boxes clipped to it (an upper bound of its kept pairs)."""
    n_tiles = len(offsets) - 1
    out = np.zeros(n_tiles, np.int64)
    for t in prange(n_tiles):
        ox, oy, xe, ye = _tile_box(t, tiles_x, width, height, tile)
        n = 0
        for e in range(offsets[t], offsets[t + 1]):
            x0, x1, y0, y1 = _clip_box(gids[e], boxes, ox, oy, xe, ye)
            n += max(x1 - x0 + 1, 0) * max(y1 - y0 + 1, 0)
        out[t] = n
    return out


def v_saved_layout(offsets, gids, boxes, width, height, tiles_x, tile, n_tasks, dtype, budget=None):
    """Buffers for :func:`v_forward` to keep its sorted pairs in, or None when their upper bound is
    above ``budget`` bytes (default SAVED_MAX_BYTES): (pairs (bound, 4) of ``dtype``, region start
    per task (nw + 1,), and, filled by the forward, pixel start and pixel count (H*W,)). float32
    pairs need the local entry indices to be exact (tile lists below 2^24 entries), else float64."""
    n_tiles = len(offsets) - 1
    if n_tiles == 0:
        return None
    if dtype == np.float32 and int(np.diff(offsets).max()) >= 1 << 24:
        dtype = np.float64
    bound = _box_pixels(offsets, gids, boxes, width, height, tiles_x, tile)
    nw = max(1, min(n_tiles, n_tasks))
    per_task = np.array([bound[w::nw].sum() for w in range(nw)], np.int64)
    total = int(per_task.sum())
    if total * SAVED_FIELDS * np.dtype(dtype).itemsize > (SAVED_MAX_BYTES if budget is None else budget):
        return None
    region = np.zeros(nw + 1, np.int64)
    np.cumsum(per_task, out=region[1:])
    return (np.empty((max(total, 1), SAVED_FIELDS), dtype), region, np.zeros(width * height, np.int64),
            np.zeros(width * height, np.int32))


@njit(cache=True, parallel=True, error_model="numpy")
def _v_forward_into(offsets, gids, boxes, conics, rows, kvec, near, with_median, width, height, tiles_x, tile,
                    n_tasks, bisect, out, save, pairs, region, pix_start, pix_count):
    """:func:`v_forward` into the caller's zeroed ``out`` (and, with ``save``, the kept pairs)."""
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    for w in prange(nw):
        cursor = region[w] if save else 0
        for t in range(w, n_tiles, nw):
            e0 = offsets[t]
            if offsets[t + 1] == e0:
                continue
            rays, starts, kept, sc = _v_tile(t, offsets, gids, boxes, conics, kvec, rows, tiles_x, width,
                                             height, tile)
            sv, perm, key, tkey, tidx, pr, cnt = _v_scratch(kept)
            ox, oy, xe, ye = _tile_box(t, tiles_x, width, height, tile)
            for y in range(oy, ye + 1):
                for x in range(ox, xe + 1):
                    p = (y - oy) * tile + (x - ox)
                    m = _v_sorted(p, starts, kept, sc, sv, perm, key, tkey, tidx, cnt)
                    i = y * width + x
                    if save:
                        pix_start[i] = cursor
                        pix_count[i] = m
                        for j in range(m):
                            pairs[cursor + j, 0] = sv[0, j]
                            pairs[cursor + j, 1] = sv[2, j]
                            pairs[cursor + j, 2] = sv[3, j]
                            pairs[cursor + j, 3] = sv[4, j]
                        cursor += m
                    _products(m, sv, pr)
                    n = _composited(m, pr)
                    r = gg = b = dep = 0.0
                    for j in range(n):
                        g = gids[e0 + int(sv[0, j])]
                        wt = sv[1, j] * pr[j]
                        r += wt * rows[g, V_RGB]
                        gg += wt * rows[g, V_RGB + 1]
                        b += wt * rows[g, V_RGB + 2]
                        dep += wt * sv[2, j]
                    d2 = rays[p, 2]
                    out[i, 0], out[i, 1], out[i, 2] = r, gg, b
                    out[i, 3], out[i, 4], out[i, 5] = math.log(pr[n]), dep * d2, n
                    if with_median and m > 0:
                        tm = _median(m, sv, pr, near / d2, bisect)
                        if tm >= 0.0:
                            out[i, 6] = tm
                            out[i, 7] = 1.0
    return out


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _v_pixel_backward(i, m, sv, pr, g_a, g_t, g_p, d0, d1, d2, e0, gids, rows, grad, median_t, valid,
                      min_slope, buf):
    """Pixel i's gradients (its m kept pairs sorted in sv, as :func:`_v_sorted` leaves them) added to
    the per-entry rows of ``buf``."""
    gr, gg, gb, glt, gd = grad[i, 0], grad[i, 1], grad[i, 2], grad[i, 3], grad[i, 4]
    gm = grad[i, 5] if valid[i] else 0.0
    _products(m, sv, pr)
    n = _composited(m, pr)
    for j in range(m):
        g_a[j] = 0.0
        g_t[j] = 0.0
        g_p[j] = 0.0
    # compositing, back to front over the composited prefix
    acc = 0.0
    for j in range(n - 1, -1, -1):
        e = e0 + int(sv[0, j])
        g = gids[e]
        a, tr = sv[1, j], pr[j]
        wt = a * tr
        fg = gr * rows[g, V_RGB] + gg * rows[g, V_RGB + 1] + gb * rows[g, V_RGB + 2] + gd * sv[2, j] * d2
        g_a[j] = tr * fg - (acc + glt) / (1.0 - a)
        g_t[j] = wt * gd * d2
        acc += wt * fg
        buf[e, 13] += wt * gr
        buf[e, 14] += wt * gg
        buf[e, 15] += wt * gb
    # median: dt/dtheta = -(dF/dtheta) / (dF/dt), |dF/dt| clamped below at min_slope (the products
    # pr are not needed any more: their array is the median's scratch)
    if gm != 0.0 and m > 0:
        _median_vjp(median_t[i], gm, min_slope, m, sv[2], sv[3], sv[1], g_a, g_p, g_t, pr)
    for j in range(m):
        e = e0 + int(sv[0, j])
        g = gids[e]
        gq = 0.0
        ex = sv[5, j]  # exp(-q*/2), or -1 where alpha is clamped at ALPHA_MAX
        if ex >= 0.0:
            buf[e, 12] += g_a[j] * ex
            gq = g_a[j] * rows[g, V_OPACITY] * ex * -0.5
        gts, gpr = g_t[j], g_p[j]
        if gq == 0.0 and gts == 0.0 and gpr == 0.0:
            continue
        # chain (q*, t*, prec) -> (a = M d, m0): with p = |a|^2, c = a x m0,
        # s = a . m0, q = |c|^2 / p, t* = s / p:
        # g_a = 2 a g_p' + m0 g_s + m0 x g_c, g_m0 = a g_s + g_c x a
        a0, a1, a2, c0, c1, c2 = _v_pair(d0, d1, d2, g, rows)
        m_0, m_1, m_2 = rows[g, V_M0], rows[g, V_M0 + 1], rows[g, V_M0 + 2]
        prec = sv[3, j]
        sdot = sv[2, j] * prec
        gpp = gpr - gq * sv[4, j] / prec - gts * sdot / (prec * prec)
        gs = gts / prec
        k2 = 2.0 * gq / prec
        gc0, gc1, gc2 = k2 * c0, k2 * c1, k2 * c2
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


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _no_grad(grad, valid, i):
    return (grad[i, 0] == 0.0 and grad[i, 1] == 0.0 and grad[i, 2] == 0.0 and grad[i, 3] == 0.0
            and grad[i, 4] == 0.0 and (grad[i, 5] == 0.0 or not valid[i]))


@njit(cache=True, parallel=True, error_model="numpy")
def v_backward(offsets, gids, boxes, conics, rows, kvec, median_t, valid, min_slope, grad, width, height,
               tiles_x, tile, buf, n_tasks):
    """Per-entry gradients into ``buf`` (P, N_GRAD_V); grad (H*W, 6): d rgb, d log T, d depth, d median t.

    median_t, valid (H*W,): the forward's solution (the implicit gradient is taken there). The pairs
    are evaluated and sorted again, as in the forward (:func:`v_backward_saved` reads the forward's)."""
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    for w in prange(nw):
        for t in range(w, n_tiles, nw):
            e0 = offsets[t]
            if offsets[t + 1] == e0:
                continue
            rays, starts, kept, sc = _v_tile(t, offsets, gids, boxes, conics, kvec, rows, tiles_x, width,
                                             height, tile)
            sv, perm, key, tkey, tidx, pr, cnt = _v_scratch(kept)
            cap = sv.shape[1]
            g_a, g_t, g_p = np.empty(cap), np.empty(cap), np.empty(cap)
            ox, oy, xe, ye = _tile_box(t, tiles_x, width, height, tile)
            for y in range(oy, ye + 1):
                for x in range(ox, xe + 1):
                    p = (y - oy) * tile + (x - ox)
                    i = y * width + x
                    if _no_grad(grad, valid, i):
                        continue
                    m = _v_sorted(p, starts, kept, sc, sv, perm, key, tkey, tidx, cnt)
                    _v_pixel_backward(i, m, sv, pr, g_a, g_t, g_p, rays[p, 0], rays[p, 1], rays[p, 2], e0,
                                      gids, rows, grad, median_t, valid, min_slope, buf)


@njit(cache=True, parallel=True, error_model="numpy")
def v_backward_saved(offsets, gids, rows, kvec, pairs, pix_start, pix_count, median_t, valid, min_slope, grad,
                     width, height, tiles_x, tile, buf, n_tasks):
    """:func:`v_backward` from the forward's sorted pairs (:func:`v_saved_layout`): alphas and
    exp(-q*/2) are recomputed from q* and the opacities by the forward's own loop (:func:`_v_alphas`),
    so every value is the forward's when the pairs are float64 (float32 pairs round t*, precision
    and q* to float32)."""
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    for w in prange(nw):
        for t in range(w, n_tiles, nw):
            e0 = offsets[t]
            if offsets[t + 1] == e0:
                continue
            ox, oy, xe, ye = _tile_box(t, tiles_x, width, height, tile)
            cap = 0
            for y in range(oy, ye + 1):
                for x in range(ox, xe + 1):
                    cap = max(cap, pix_count[y * width + x])
            sv = np.empty((6, cap))
            pr = np.empty(cap + 1)
            g_a, g_t, g_p = np.empty(cap), np.empty(cap), np.empty(cap)
            for y in range(oy, ye + 1):
                for x in range(ox, xe + 1):
                    i = y * width + x
                    if _no_grad(grad, valid, i):
                        continue
                    m = pix_count[i]
                    j0 = pix_start[i]
                    for j in range(m):
                        k = pairs[j0 + j, 0]
                        sv[0, j] = k
                        sv[1, j] = rows[gids[e0 + int(k)], V_OPACITY]
                        sv[2, j] = pairs[j0 + j, 1]
                        sv[3, j] = pairs[j0 + j, 2]
                        sv[4, j] = pairs[j0 + j, 3]
                    _v_alphas(m, sv[1], sv[4], sv[5])
                    d0, d1, d2 = _unit_ray(x, y, kvec)
                    _v_pixel_backward(i, m, sv, pr, g_a, g_t, g_p, d0, d1, d2, e0, gids, rows, grad, median_t,
                                      valid, min_slope, buf)
