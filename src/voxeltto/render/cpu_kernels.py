"""Numba kernels of both renderers for the CPU: the compiled twin of :mod:`.reference`.

Plain ``@njit`` functions on numpy arrays; the autograd glue lives in :mod:`.cpu`. Work is split
by 16 x 16 tiles: ``n_tasks`` prange tasks, task w running tiles w, w + n_tasks, ... (interleaved,
so every thread gets a share of the costly image regions under numba's static schedule); every
tile's arithmetic, and hence the result, is the same for any thread count and task count. Inside
a tile the Gaussians of its list are scattered to the pixels of their conservative box whose
centres their silhouette conic can hold (the box and conic come from the same 1/255 contour, so
nothing the reference composites is left out), then each pixel runs its own list:

R (3DGS): the list in camera-z order of the means, alpha = o exp(power) of the EWA conic.
V (stochastic solid): per pair the exact ray evaluation (q*, t*, precision along the unit ray, the
cross-product form of ``reference.ray_peaks``), the kept pairs (alpha >= 1/255) sorted by t*
(stable), front-to-back compositing, and the median of the full product T(t) = prod_i T_i(t)
(``median.py`` has the formulas), solved in float64 by safeguarded Newton-bisection to
convergence rather than a fixed number of steps.

Compositing (both modes), with T_i = prod_{j<i} (1 - a_j) and w_i = a_i T_i over the composited
prefix (a pair whose inclusive transmittance would drop below T_MIN ends the pixel; the products
are taken directly, in float64, where the reference sums log(1 - a) in float32):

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

from .median import LOG_HALF
from .project import ALPHA_MAX, ALPHA_MIN, T_MIN
from .reference import TAIL_SIGMAS

__all__ = ["bin_tiles", "r_forward", "r_backward", "v_forward", "v_backward", "reduce_entries", "N_GRAD_R",
           "N_GRAD_V"]

FAR_E2 = 40.0  # 1/2 prec u^2 beyond which a Gaussian's factor G < exp(-40) = 4e-18: treated as 0
NEWTON_TOL = 1e-7  # a Newton step below this (relative) ends the solve (measured error ~1e-12)
SPAN_EPS_PX = 1e-3  # slack of the per-row silhouette spans (rounding in the quadratic's roots)
P_FLOOR = 1e-300  # transmittance products are kept above this (log stays finite)
MAX_ITERS = 100
N_GRAD_R = 10
N_GRAD_V = 16


@njit(cache=True, nogil=True, error_model="numpy")
def _sort_by_key(ids, key, tmp):
    """Stable in-place sort of ``ids`` by key[ids] (bottom-up merge sort, insertion sort runs)."""
    n = len(ids)
    run = 16
    for s0 in range(0, n, run):
        s1 = min(s0 + run, n)
        for i in range(s0 + 1, s1):
            v = ids[i]
            kv = key[v]
            j = i - 1
            while j >= s0 and key[ids[j]] > kv:
                ids[j + 1] = ids[j]
                j -= 1
            ids[j + 1] = v
    width = run
    in_tmp = False  # which buffer holds the current runs
    while width < n:
        src = tmp if in_tmp else ids
        dst = ids if in_tmp else tmp
        for lo in range(0, n, 2 * width):
            mid = min(lo + width, n)
            hi = min(lo + 2 * width, n)
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                if key[src[j]] < key[src[i]]:
                    dst[k] = src[j]
                    j += 1
                else:
                    dst[k] = src[i]
                    i += 1
                k += 1
            while i < mid:
                dst[k] = src[i]
                i += 1
                k += 1
            while j < hi:
                dst[k] = src[j]
                j += 1
                k += 1
        in_tmp = not in_tmp
        width *= 2
    if in_tmp:
        ids[:] = tmp[:n]


@njit(cache=True, nogil=True, error_model="numpy")
def bin_tiles(boxes, order, width, height, tile):
    """Per-tile Gaussian lists (offsets (T + 1,), gids (P,)) of the pixel boxes, each list in the
    order of ``order`` (all Gaussian ids: R passes them by camera z of the means, V by index)."""
    tiles_x = (width + tile - 1) // tile
    tiles_y = (height + tile - 1) // tile
    nt = tiles_x * tiles_y
    counts = np.zeros(nt + 1, np.int64)
    for g in range(boxes.shape[0]):
        x0, x1, y0, y1 = boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3]
        if x1 < x0 or y1 < y0:
            continue
        for ty in range(y0 // tile, y1 // tile + 1):
            for tx in range(x0 // tile, x1 // tile + 1):
                counts[ty * tiles_x + tx + 1] += 1
    for t in range(nt):
        counts[t + 1] += counts[t]
    fill = counts[:-1].copy()
    gids = np.empty(counts[nt], np.int64)
    for g in order:
        x0, x1, y0, y1 = boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3]
        if x1 < x0 or y1 < y0:
            continue
        for ty in range(y0 // tile, y1 // tile + 1):
            for tx in range(x0 // tile, x1 // tile + 1):
                t = ty * tiles_x + tx
                gids[fill[t]] = g
                fill[t] += 1
    return counts, gids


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
def _pixel_lists(t, offsets, gids, boxes, conics, kspan, tiles_x, width, height, tile):
    """CSR of the tile's list entries per pixel (entries keep the list's order): each Gaussian goes
    to the pixels of its box whose centres its silhouette conic can hold (:func:`_row_span`).

    Returns (starts (tile*tile + 1,), ents (pairs,)) with entry indices local to the tile
    (entry e0 + k of the list is k)."""
    npix = tile * tile
    ox = (t % tiles_x) * tile
    oy = (t // tiles_x) * tile
    xe = min(ox + tile, width) - 1
    ye = min(oy + tile, height) - 1
    starts = np.zeros(npix + 1, np.int64)
    e0, e1 = offsets[t], offsets[t + 1]
    span = np.empty((e1 - e0, tile, 2), np.int32)  # per entry and tile row: first, last pixel x
    for e in range(e0, e1):
        g = gids[e]
        x0, x1 = max(boxes[g, 0], ox), min(boxes[g, 1], xe)
        y0, y1 = max(boxes[g, 2], oy), min(boxes[g, 3], ye)
        for y in range(y0, y1 + 1):
            xa, xb = _row_span(g, y, x0, x1, conics, kspan)
            span[e - e0, y - oy, 0], span[e - e0, y - oy, 1] = xa, xb
            for x in range(xa, xb + 1):
                starts[(y - oy) * tile + (x - ox) + 1] += 1
    for p in range(npix):
        starts[p + 1] += starts[p]
    fill = starts[:-1].copy()
    ents = np.empty(starts[npix], np.int32)
    for e in range(e0, e1):
        g = gids[e]
        y0, y1 = max(boxes[g, 2], oy), min(boxes[g, 3], ye)
        for y in range(y0, y1 + 1):
            for x in range(span[e - e0, y - oy, 0], span[e - e0, y - oy, 1] + 1):
                p = (y - oy) * tile + (x - ox)
                ents[fill[p]] = e - e0
                fill[p] += 1
    return starts, ents


# ------------------------------------------------------------------------------------------------
# R
# ------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, error_model="numpy")
def _local(t, offsets, gids, rows):
    """The tile's packed rows in list order (cache-local copies)."""
    e0, e1 = offsets[t], offsets[t + 1]
    loc = np.empty((e1 - e0, rows.shape[1]))
    for k in range(e1 - e0):
        loc[k] = rows[gids[e0 + k]]
    return loc


@njit(cache=True, nogil=True, error_model="numpy")
def _tile(t, offsets, gids, boxes, conics, kspan, rows, tiles_x, width, height, tile):
    """Pixel lists (:func:`_pixel_lists`) and packed local rows (:func:`_local`) of tile t."""
    starts, ents = _pixel_lists(t, offsets, gids, boxes, conics, kspan, tiles_x, width, height, tile)
    return starts, ents, _local(t, offsets, gids, rows)


@njit(cache=True, nogil=True, error_model="numpy")
def _r_pair(px, py, k, loc):
    """(power, alpha, clamped, skip) of local Gaussian k at pixel centre (px, py)."""
    dx = px - loc[k, 0]
    dy = py - loc[k, 1]
    power = -0.5 * (loc[k, 2] * dx * dx + loc[k, 4] * dy * dy) - loc[k, 3] * dx * dy
    if power > 0.0 or power < loc[k, 6]:
        return power, 0.0, False, True
    a = loc[k, 5] * math.exp(power)
    clamped = a > ALPHA_MAX
    if clamped:
        a = ALPHA_MAX
    return power, a, clamped, a < ALPHA_MIN


@njit(cache=True, nogil=True, error_model="numpy")
def _r_scratch(starts, tile):
    cap = 0
    for p in range(tile * tile):
        cap = max(cap, starts[p + 1] - starts[p])
    return (np.empty(cap, np.int64), np.empty(cap), np.empty(cap), np.empty(cap),
            np.empty(cap, np.bool_))


@njit(cache=True, nogil=True, error_model="numpy")
def _r_prefix(px, py, p, starts, ents, loc, s_k, s_a, s_t, s_pw, s_cl):
    """The composited pairs of pixel p in list order: local index, alpha, transmittance before it,
    power, clamped; returns their count and the final transmittance."""
    tr = 1.0
    m = 0
    for j in range(starts[p], starts[p + 1]):
        k = ents[j]
        power, a, clamped, skip = _r_pair(px, py, k, loc)
        if skip:
            continue
        nxt = tr * (1.0 - a)
        if nxt < T_MIN:
            break
        s_k[m], s_a[m], s_t[m], s_pw[m], s_cl[m] = k, a, tr, power, clamped
        tr = nxt
        m += 1
    return m, tr


@njit(cache=True, parallel=True, error_model="numpy")
def r_forward(offsets, gids, boxes, conics, rows, width, height, tiles_x, tile, n_tasks):
    """(H*W, 6) float64: rgb, log T_final, expected depth sum w z, n composited."""
    kspan = np.array([1.0, 1.0, 0.0, 0.0])  # R conics are in pixel coordinates
    out = np.zeros((width * height, 6))
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    for w in prange(nw):
        for t in range(w, n_tiles, nw):
            if offsets[t + 1] == offsets[t]:
                continue
            starts, ents, loc = _tile(t, offsets, gids, boxes, conics, kspan, rows, tiles_x, width, height,
                                      tile)
            s_k, s_a, s_t, s_pw, s_cl = _r_scratch(starts, tile)
            ox = (t % tiles_x) * tile
            oy = (t // tiles_x) * tile
            for p in range(tile * tile):
                x = ox + p % tile
                y = oy + p // tile
                if x >= width or y >= height:
                    continue
                n, tr = _r_prefix(x + 0.5, y + 0.5, p, starts, ents, loc, s_k, s_a, s_t, s_pw, s_cl)
                r = gg = b = dep = 0.0
                for j in range(n):
                    k = s_k[j]
                    w = s_a[j] * s_t[j]
                    r += w * loc[k, 7]
                    gg += w * loc[k, 8]
                    b += w * loc[k, 9]
                    dep += w * loc[k, 10]
                i = y * width + x
                out[i, 0], out[i, 1], out[i, 2] = r, gg, b
                out[i, 3], out[i, 4], out[i, 5] = math.log(tr), dep, n
    return out


@njit(cache=True, parallel=True, error_model="numpy")
def r_backward(offsets, gids, boxes, conics, rows, grad, width, height, tiles_x, tile, buf, n_tasks):
    """Per-entry gradients into ``buf`` (P, N_GRAD_R); grad (H*W, 5): d rgb, d log T, d depth."""
    kspan = np.array([1.0, 1.0, 0.0, 0.0])  # R conics are in pixel coordinates
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    for w in prange(nw):
        for t in range(w, n_tiles, nw):
            if offsets[t + 1] == offsets[t]:
                continue
            starts, ents, loc = _tile(t, offsets, gids, boxes, conics, kspan, rows, tiles_x, width, height,
                                      tile)
            e0 = offsets[t]
            ox = (t % tiles_x) * tile
            oy = (t // tiles_x) * tile
            s_k, s_a, s_t, s_pw, s_cl = _r_scratch(starts, tile)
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
                m, _ = _r_prefix(px, py, p, starts, ents, loc, s_k, s_a, s_t, s_pw, s_cl)
                acc = 0.0
                for j in range(m - 1, -1, -1):
                    k = s_k[j]
                    e = e0 + k
                    a, tr = s_a[j], s_t[j]
                    w = a * tr
                    fg = gr * loc[k, 7] + gg * loc[k, 8] + gb * loc[k, 9] + gd * loc[k, 10]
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
                    dx = px - loc[k, 0]
                    dy = py - loc[k, 1]
                    buf[e, 0] += gp * (loc[k, 2] * dx + loc[k, 3] * dy)
                    buf[e, 1] += gp * (loc[k, 4] * dy + loc[k, 3] * dx)
                    buf[e, 2] += gp * (-0.5 * dx * dx)
                    buf[e, 3] += gp * (-dx * dy)
                    buf[e, 4] += gp * (-0.5 * dy * dy)


# ------------------------------------------------------------------------------------------------
# V
# ------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, error_model="numpy")
def _v_pair(d0, d1, d2, k, loc):
    """(a = M d, c = a x m0) of local Gaussian k on the unit ray d."""
    a0 = loc[k, 0] * d0 + loc[k, 1] * d1 + loc[k, 2] * d2
    a1 = loc[k, 3] * d0 + loc[k, 4] * d1 + loc[k, 5] * d2
    a2 = loc[k, 6] * d0 + loc[k, 7] * d1 + loc[k, 8] * d2
    m_0, m_1, m_2 = loc[k, 9], loc[k, 10], loc[k, 11]
    c0 = a1 * m_2 - a2 * m_1
    c1 = a2 * m_0 - a0 * m_2
    c2 = a0 * m_1 - a1 * m_0
    return a0, a1, a2, c0, c1, c2


@njit(cache=True, nogil=True, error_model="numpy")
def _v_list(p, starts, ents, d0, d1, d2, loc, sc, sv, perm, tmp):
    """Kept pairs of pixel p sorted by t* (stable), in sv[:, :m] (rows: local index, alpha, t*,
    prec, q*, clamped); sc is unsorted scratch of the same shape. Returns m.

    q* = |M d x M mu|^2 / |M d|^2, t* = (M d . M mu) / |M d|^2, precision |M d|^2 (unit d)."""
    m = 0
    for j in range(starts[p], starts[p + 1]):
        k = ents[j]
        a0, a1, a2, c0, c1, c2 = _v_pair(d0, d1, d2, k, loc)
        prec = a0 * a0 + a1 * a1 + a2 * a2
        cc = c0 * c0 + c1 * c1 + c2 * c2
        if cc > loc[k, 13] * prec:  # q* > level: alpha < ALPHA_MIN, no exp needed
            continue
        q = cc / prec
        a = loc[k, 12] * math.exp(-0.5 * q)
        clamped = a > ALPHA_MAX
        if clamped:
            a = ALPHA_MAX
        if not (a >= ALPHA_MIN):
            continue
        sc[0, m], sc[1, m], sc[3, m], sc[4, m], sc[5, m] = k, a, prec, q, 1.0 if clamped else 0.0
        sc[2, m] = (a0 * loc[k, 9] + a1 * loc[k, 10] + a2 * loc[k, 11]) / prec
        perm[m] = m
        m += 1
    if m > 1:
        _sort_by_key(perm[:m], sc[2], tmp)
    for j in range(m):
        src = perm[j]
        for r in range(6):
            sv[r, j] = sc[r, src]
    return m


@njit(cache=True, nogil=True, error_model="numpy")
def _products(m, sv, pr):
    """pr[i] = prod_{j<i} (1 - alpha_j) (i = 0..m), floored at P_FLOOR."""
    pr[0] = 1.0
    for i in range(m):
        pr[i + 1] = max(pr[i] * (1.0 - sv[1, i]), P_FLOOR)


@njit(cache=True, nogil=True, error_model="numpy")
def _log_t(t, m, sv, pr, reach):
    """log T(t) and d log T / dt of the pixel's kept pairs (sorted by t*).

    A pair with |t - t*| > its reach sqrt(2 FAR_E2 / prec) has G < exp(-FAR_E2): its factor is
    1 before its peak and 1 - alpha after it. With ``reach`` the largest of them, only the pairs
    with t* in [t - reach, t + reach] (two binary searches) are evaluated; the ones before come
    from the prefix products ``pr``. The factors are multiplied and one log taken."""
    ts = sv[2, :m]
    i0 = np.searchsorted(ts, t - reach)
    i1 = np.searchsorted(ts, t + reach, side="right")
    prod = pr[i0]
    fp = 0.0
    for i in range(i0, i1):
        u = t - sv[2, i]
        e2 = 0.5 * sv[3, i] * u * u
        if e2 > FAR_E2:
            if u > 0.0:
                prod *= 1.0 - sv[1, i]
            continue
        G = sv[1, i] * math.exp(-e2)
        sq = math.sqrt(1.0 - G)
        if u > 0.0:
            prod *= (1.0 - sv[1, i]) / sq
        else:
            prod *= sq
        fp -= 0.5 * sv[3, i] * abs(u) * G / (1.0 - G)
    return math.log(max(prod, P_FLOOR)), fp


@njit(cache=True, nogil=True, error_model="numpy")
def _median(m, sv, pr, t_near):
    """Ray distance where T = 1/2, or -1 when the bracket [t_near, far] does not hold the root."""
    reach = 0.0
    for i in range(m):
        reach = max(reach, math.sqrt(2.0 * FAR_E2 / sv[3, i]))
    f_inf = math.log(pr[m]) - LOG_HALF
    if not (f_inf < 0.0):
        return -1.0
    lo = t_near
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


@njit(cache=True, nogil=True, error_model="numpy")
def _unit_ray(x, y, kvec):
    r0 = (x + 0.5 - kvec[2]) / kvec[0]
    r1 = (y + 0.5 - kvec[3]) / kvec[1]
    nrm = math.sqrt(r0 * r0 + r1 * r1 + 1.0)
    return r0 / nrm, r1 / nrm, 1.0 / nrm


@njit(cache=True, nogil=True, error_model="numpy")
def _v_pixel(x, y, p, kvec, starts, ents, loc, sc, sv, perm, tmp, pr):
    """Pixel (x, y) (tile pixel p): its unit ray, kept pairs in t* order (sv), transmittance
    products (pr); returns (d0, d1, d2, kept count m, composited count n)."""
    d0, d1, d2 = _unit_ray(x, y, kvec)
    m = _v_list(p, starts, ents, d0, d1, d2, loc, sc, sv, perm, tmp)
    _products(m, sv, pr)
    n = 0
    while n < m and pr[n + 1] >= T_MIN:
        n += 1
    return d0, d1, d2, m, n


@njit(cache=True, nogil=True, error_model="numpy")
def _scratch(starts, tile):
    cap = 0
    for p in range(tile * tile):
        cap = max(cap, starts[p + 1] - starts[p])
    return (np.empty((6, cap)), np.empty((6, cap)), np.empty(cap, np.int64), np.empty(cap, np.int64),
            np.empty(cap + 1))


@njit(cache=True, parallel=True, error_model="numpy")
def v_forward(offsets, gids, boxes, conics, rows, kvec, near, with_median, width, height, tiles_x, tile,
              n_tasks):
    """(H*W, 8) float64: rgb, log T, expected depth (z of the peaks), n, median t, valid."""
    kspan = kvec  # V conics are in normalised image coordinates (z = 1 rays)
    out = np.zeros((width * height, 8))
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    for w in prange(nw):
        for t in range(w, n_tiles, nw):
            if offsets[t + 1] == offsets[t]:
                continue
            starts, ents, loc = _tile(t, offsets, gids, boxes, conics, kspan, rows, tiles_x, width, height,
                                      tile)
            sc, sv, perm, tmp, pr = _scratch(starts, tile)
            ox = (t % tiles_x) * tile
            oy = (t // tiles_x) * tile
            for p in range(tile * tile):
                x = ox + p % tile
                y = oy + p // tile
                if x >= width or y >= height:
                    continue
                d0, d1, d2, m, n = _v_pixel(x, y, p, kvec, starts, ents, loc, sc, sv, perm, tmp, pr)
                r = gg = b = dep = 0.0
                for j in range(n):
                    k = int(sv[0, j])
                    w = sv[1, j] * pr[j]
                    r += w * loc[k, 14]
                    gg += w * loc[k, 15]
                    b += w * loc[k, 16]
                    dep += w * sv[2, j]
                i = y * width + x
                out[i, 0], out[i, 1], out[i, 2] = r, gg, b
                out[i, 3], out[i, 4], out[i, 5] = math.log(pr[n]), dep * d2, n
                if with_median and m > 0:
                    tm = _median(m, sv, pr, near / d2)
                    if tm >= 0.0:
                        out[i, 6] = tm
                        out[i, 7] = 1.0
    return out


@njit(cache=True, parallel=True, error_model="numpy")
def v_backward(offsets, gids, boxes, conics, rows, kvec, median_t, valid, min_slope, grad, width, height,
               tiles_x, tile, buf, n_tasks):
    """Per-entry gradients into ``buf`` (P, N_GRAD_V); grad (H*W, 6): d rgb, d log T, d depth, d median t.

    median_t, valid (H*W,): the forward's solution (the implicit gradient is taken there)."""
    kspan = kvec  # V conics are in normalised image coordinates (z = 1 rays)
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    for w in prange(nw):
        for t in range(w, n_tiles, nw):
            if offsets[t + 1] == offsets[t]:
                continue
            starts, ents, loc = _tile(t, offsets, gids, boxes, conics, kspan, rows, tiles_x, width, height,
                                      tile)
            sc, sv, perm, tmp, pr = _scratch(starts, tile)
            cap = sv.shape[1]
            g_a = np.empty(cap)
            g_t = np.empty(cap)
            g_p = np.empty(cap)
            e0 = offsets[t]
            ox = (t % tiles_x) * tile
            oy = (t // tiles_x) * tile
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
                d0, d1, d2, m, n = _v_pixel(x, y, p, kvec, starts, ents, loc, sc, sv, perm, tmp, pr)
                for j in range(m):
                    g_a[j] = 0.0
                    g_t[j] = 0.0
                    g_p[j] = 0.0
                # compositing, back to front over the composited prefix
                acc = 0.0
                for j in range(n - 1, -1, -1):
                    k = int(sv[0, j])
                    e = e0 + k
                    a, tr = sv[1, j], pr[j]
                    w = a * tr
                    fg = gr * loc[k, 14] + gg * loc[k, 15] + gb * loc[k, 16] + gd * sv[2, j] * d2
                    g_a[j] = tr * fg - (acc + glt) / (1.0 - a)
                    g_t[j] = w * gd * d2
                    acc += w * fg
                    buf[e, 13] += w * gr
                    buf[e, 14] += w * gg
                    buf[e, 15] += w * gb
                # median: dt/dtheta = -(dF/dtheta) / (dF/dt), |dF/dt| clamped below at min_slope
                if gm != 0.0 and m > 0:
                    tm = median_t[i]
                    dfdt = 0.0
                    for j in range(m):
                        u = tm - sv[2, j]
                        G = sv[1, j] * math.exp(-0.5 * sv[3, j] * u * u)
                        s = -0.5 if u > 0.0 else 0.5
                        dfdt += s * sv[3, j] * u * G / (1.0 - G)
                    kk = gm / (-min(dfdt, -min_slope))
                    for j in range(m):
                        u = tm - sv[2, j]
                        ex = math.exp(-0.5 * sv[3, j] * u * u)
                        G = sv[1, j] * ex
                        after = u > 0.0
                        s = -0.5 if after else 0.5
                        inv = 1.0 / (1.0 - G)
                        da = -s * ex * inv
                        if after:
                            da -= 1.0 / (1.0 - sv[1, j])
                        g_a[j] += kk * da
                        g_p[j] += kk * (s * u * u * G * inv * 0.5)
                        g_t[j] += kk * (-s * sv[3, j] * u * G * inv)
                for j in range(m):
                    k = int(sv[0, j])
                    e = e0 + k
                    gq = 0.0
                    if sv[5, j] == 0.0:  # not clamped at ALPHA_MAX
                        ex = math.exp(-0.5 * sv[4, j])
                        buf[e, 12] += g_a[j] * ex
                        gq = g_a[j] * loc[k, 12] * ex * -0.5
                    gts, gpr = g_t[j], g_p[j]
                    if gq == 0.0 and gts == 0.0 and gpr == 0.0:
                        continue
                    # chain (q*, t*, prec) -> (a = M d, m0): with p = |a|^2, c = a x m0, s = a . m0,
                    # q = |c|^2 / p, t* = s / p: g_a = 2 a g_p' + m0 g_s + m0 x g_c, g_m0 = a g_s + g_c x a
                    a0, a1, a2, c0, c1, c2 = _v_pair(d0, d1, d2, k, loc)
                    m_0, m_1, m_2 = loc[k, 9], loc[k, 10], loc[k, 11]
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


@njit(cache=True, parallel=True, error_model="numpy")
def reduce_entries(buf, gids, n):
    """(n, C) float64 per-Gaussian sums of the per-entry rows, each column summed in entry order."""
    C = buf.shape[1]
    out = np.zeros((n, C))
    for c in prange(C):
        for e in range(buf.shape[0]):
            out[gids[e], c] += buf[e, c]
    return out
