"""Numba kernels of both renderers for the CPU: the compiled twin of :mod:`.reference`.

Plain ``@njit`` functions on numpy arrays; the autograd glue lives in :mod:`.cpu`. Work is split
by 16 x 16 tiles: ``n_tasks`` prange tasks, task w running tiles w, w + n_tasks, ... (interleaved,
so every thread gets a share of the costly image regions under numba's static schedule); every
tile's arithmetic, and hence the result, is the same for any thread count and task count. Inside
a tile each Gaussian of its list reaches the pixels of its conservative box (R: all of them, its
per-pair test is one quadratic form; V: those whose centres its silhouette conic can hold,
:func:`_row_span`; box and conic come from the same 1/255 contour, so nothing the reference
composites is left out). The tile is processed Gaussian-major: each Gaussian's packed row is read
once and applied to those pixels.

R (3DGS): the tile list is in camera-z order of the means, which is each pixel's compositing
order, so the Gaussians composite straight into per-pixel accumulators (alpha = o exp(power) of
the EWA conic); a pixel finishes when its next pair would drop T below T_MIN, the tile when all
its pixels have. The backward walks the list back to front from each pixel's last composited
entry (kept by the forward), recovering T_i = T_{i+1} / (1 - a_i).
V (stochastic solid): per pair the exact ray evaluation (q*, t*, precision along the unit ray, the
cross-product form of ``reference.ray_peaks``) into per-pixel slots; each pixel sorts its kept
pairs (alpha >= 1/255) by t* (a stable sort on copies of the keys), composites front to
back and solves the median of the full product T(t) = prod_i T_i(t) (``median.py`` has the
formulas) in float64 by safeguarded Newton-bisection to convergence rather than a fixed number of
steps. With a backward to come, the forward keeps every pixel's sorted pairs (:func:`v_saved_layout`,
float32 for float32 inputs) and the backward reads them instead of evaluating and sorting the pairs
again (:func:`v_backward_saved`); above SAVED_MAX_BYTES it recomputes them (:func:`v_backward`).

Compositing (both modes), with T_i = prod_{j<i} (1 - a_j) and w_i = a_i T_i over the composited
prefix (a pair whose inclusive transmittance would drop below T_MIN ends the pixel; the products
are taken directly, in float64, where the reference sums log(1 - a) in float32):

    dL/dc_i = w_i g_rgb,   dL/df_i = w_i g_f,
    dL/da_i = T_i (g . f_i) - (sum_{j>i} w_j (g . f_j) + g_logT) / (1 - a_i),

evaluated back to front with one running sum per pixel. Each pair's gradient goes to the slot
of its tile-list entry (a tile owns a contiguous range of entries, so no two threads write the
same slot; R sums a Gaussian's pixels in registers and writes its slot once) and the entries are
summed per Gaussian in entry order: deterministic, whatever the number of threads. All
per-pixel arithmetic is float64; the outputs are cast back to the inputs' dtype by the caller.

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

__all__ = ["bin_tiles", "depth_order", "r_forward", "r_backward", "v_forward", "v_backward",
           "v_backward_saved", "v_saved_layout", "reduce_entries", "gather_rows", "N_GRAD_R", "N_GRAD_V"]

FAR_E2 = 40.0  # 1/2 prec u^2 beyond which a Gaussian's factor G < exp(-40) = 4e-18: treated as 0
NEWTON_TOL = 1e-7  # a Newton step below this (relative) ends the solve (measured error ~1e-12)
SPAN_EPS_PX = 1e-3  # slack of the per-row silhouette spans (rounding in the quadratic's roots)
P_FLOOR = 1e-300  # transmittance products are kept above this (log stays finite)
LOG_P_FLOOR = math.log(P_FLOOR)
MAX_ITERS = 100
N_GRAD_R = 10
N_GRAD_V = 16


BUCKET_MAX = 32  # a bucket larger than this (clustered keys): the merge sort instead


@njit(cache=True, nogil=True, error_model="numpy")
def _insertion(key, idx, s0, s1):
    """Stable insertion sort of key[s0:s1], carrying idx."""
    for i in range(s0 + 1, s1):
        kv, v = key[i], idx[i]
        j = i - 1
        while j >= s0 and key[j] > kv:
            key[j + 1], idx[j + 1] = key[j], idx[j]
            j -= 1
        key[j + 1], idx[j + 1] = kv, v


@njit(cache=True, nogil=True, error_model="numpy")
def _sort_keys(key, idx, tkey, tidx, cnt, n):
    """Stable in-place sort of key[:n], carrying idx[:n] (tkey, tidx: scratch of the same length,
    cnt: of n + 1).

    One counting pass into n buckets of equal width over [min, max], then an insertion sort of the
    whole array, which only moves keys within their bucket. b(k) = floor((k - min) n / (max - min))
    is non-decreasing in k (each rounded operation is monotone), so the result is the stable sort.
    On the per-pixel t* of a head-like scene (55 keys on average) this takes 0.78 us against
    2.3 us for :func:`_merge_sort`, which remains for clustered keys (a bucket above BUCKET_MAX)
    and non-finite keys; up to 16 keys are insertion-sorted directly."""
    if n <= 16:
        _insertion(key, idx, 0, n)
        return
    lo = hi = key[0]
    nan = False
    for i in range(n):
        lo = min(lo, key[i])
        hi = max(hi, key[i])
        nan = nan or key[i] != key[i]
    span = hi - lo
    if span == 0.0 and not nan:
        return
    scale = n / span
    if nan or not (span > 0.0 and math.isfinite(scale) and math.isfinite(span)):
        _merge_sort(key, idx, tkey, tidx, n)
        return
    cnt[:n + 1] = 0
    for i in range(n):
        cnt[min(int((key[i] - lo) * scale), n - 1) + 1] += 1
    big = 0
    for b in range(n):
        big = max(big, cnt[b + 1])
        cnt[b + 1] += cnt[b]
    if big > BUCKET_MAX:
        _merge_sort(key, idx, tkey, tidx, n)
        return
    for i in range(n):
        b = min(int((key[i] - lo) * scale), n - 1)
        j = cnt[b]
        cnt[b] = j + 1
        tkey[j], tidx[j] = key[i], idx[i]
    for i in range(n):
        key[i], idx[i] = tkey[i], tidx[i]
    _insertion(key, idx, 0, n)


@njit(cache=True, nogil=True, error_model="numpy")
def _merge_sort(key, idx, tkey, tidx, n):
    """Stable in-place sort of key[:n], carrying idx[:n] (bottom-up merge sort over insertion-sorted
    runs of 16; tkey, tidx: scratch of the same length)."""
    run = 16
    for s0 in range(0, n, run):
        _insertion(key, idx, s0, min(s0 + run, n))
    width = run
    in_tmp = False  # which buffers hold the current runs
    while width < n:
        sk, si = (tkey, tidx) if in_tmp else (key, idx)
        dk, di = (key, idx) if in_tmp else (tkey, tidx)
        for lo in range(0, n, 2 * width):
            mid = min(lo + width, n)
            hi = min(lo + 2 * width, n)
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                if sk[j] < sk[i]:
                    dk[k], di[k] = sk[j], si[j]
                    j += 1
                else:
                    dk[k], di[k] = sk[i], si[i]
                    i += 1
                k += 1
            while i < mid:
                dk[k], di[k] = sk[i], si[i]
                i += 1
                k += 1
            while j < hi:
                dk[k], di[k] = sk[j], si[j]
                j += 1
                k += 1
        in_tmp = not in_tmp
        width *= 2
    if in_tmp:
        key[:n] = tkey[:n]
        idx[:n] = tidx[:n]


BIN_CHUNKS = 16  # order chunks binned in parallel (fixed, so the lists never depend on the threads)


@njit(cache=True, nogil=True, error_model="numpy")
def _bin_chunk(ids, ob, tile, tiles_x, slot, gids, fill):
    """One chunk's pass of :func:`bin_tiles` over the Gaussians ``ids`` with their boxes ``ob`` (in
    the same order): slot[t] += 1 for every tile t a box touches, and with ``fill`` the Gaussian's
    id written at slot[t] first (slot then holds the next free entry)."""
    for i in range(len(ids)):
        x0, x1, y0, y1 = ob[i, 0], ob[i, 1], ob[i, 2], ob[i, 3]
        if x1 < x0 or y1 < y0:
            continue
        for ty in range(y0 // tile, y1 // tile + 1):
            for tx in range(x0 // tile, x1 // tile + 1):
                t = ty * tiles_x + tx
                if fill:
                    gids[slot[t]] = ids[i]
                slot[t] += 1


@njit(cache=True, parallel=True, error_model="numpy")
def bin_tiles(boxes, order, width, height, tile):
    """Per-tile Gaussian lists (offsets (T + 1,), gids (P,)) of the pixel boxes, each list in the
    order of ``order`` (the ids of the Gaussians with a non-empty box: for V by index,
    :func:`.cpu._nonempty`; for R by camera z, :func:`depth_order`).

    ``order`` is cut into BIN_CHUNKS contiguous chunks, counted and filled in parallel: chunk c
    writes its entries of tile t after those of chunks < c, so every list keeps the order. The
    boxes are gathered into that order once, so that both passes read them in sequence."""
    tiles_x = (width + tile - 1) // tile
    tiles_y = (height + tile - 1) // tile
    nt = tiles_x * tiles_y
    n = len(order)
    step = (n + BIN_CHUNKS - 1) // BIN_CHUNKS
    ob = np.empty((n, 4), np.int64)
    for c in prange(BIN_CHUNKS):
        for i in range(c * step, min(n, (c + 1) * step)):
            g = order[i]
            ob[i, 0], ob[i, 1], ob[i, 2], ob[i, 3] = boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3]
    per = np.zeros((BIN_CHUNKS, nt), np.int64)
    gids = np.empty(0, np.int64)
    for c in prange(BIN_CHUNKS):
        c0, c1 = c * step, min(n, (c + 1) * step)
        _bin_chunk(order[c0:c1], ob[c0:c1], tile, tiles_x, per[c], gids, False)
    counts = np.zeros(nt + 1, np.int64)
    for t in range(nt):  # tile-major prefix: per[c, t] becomes chunk c's first slot in tile t
        acc = counts[t]
        for c in range(BIN_CHUNKS):
            k = per[c, t]
            per[c, t] = acc
            acc += k
        counts[t + 1] = acc
    gids = np.empty(counts[nt], np.int64)
    for c in prange(BIN_CHUNKS):
        c0, c1 = c * step, min(n, (c + 1) * step)
        _bin_chunk(order[c0:c1], ob[c0:c1], tile, tiles_x, per[c], gids, True)
    return counts, gids


RADIX_BITS = 11  # digits of the depth order's radix sort (2048 buckets: the counts stay in L1)


@njit(cache=True, nogil=True, error_model="numpy")
def depth_order(ids, key):
    """``ids`` stably sorted by key[ids] (ties keep the order of ``ids``), for R's compositing order.

    An LSD radix sort on the float64 bit patterns made monotonic (negative: all bits flipped,
    otherwise the sign bit set; -0.0 counts as 0.0), RADIX_BITS per pass, a pass skipped when one
    digit holds every key. Binned in this order (:func:`bin_tiles`), each tile's list is the
    tile's part of one global stable sort by key. The keys must not be NaN (R sorts the camera z of
    the Gaussians it keeps, which lie in (near, far))."""
    n = len(ids)
    vals = np.empty(n)
    for i in range(n):
        vals[i] = key[ids[i]] + 0.0
    bits = vals.view(np.uint64)
    top = np.uint64(1) << np.uint64(63)
    k = np.empty(n, np.uint64)
    for i in range(n):
        b = bits[i]
        k[i] = ~b if b & top else b | top
    cur, out = ids.copy(), np.empty(n, ids.dtype)
    tmp = np.empty(n, np.uint64)
    nb = 1 << RADIX_BITS
    mask = np.uint64(nb - 1)
    count = np.empty(nb + 1, np.int64)
    for shift in range(0, 64, RADIX_BITS):
        sh = np.uint64(shift)
        count[:] = 0
        for i in range(n):
            count[((k[i] >> sh) & mask) + 1] += 1
        if n == 0 or count.max() == n:
            continue
        for d in range(nb):
            count[d + 1] += count[d]
        for i in range(n):
            d = (k[i] >> sh) & mask
            j = count[d]
            count[d] = j + 1
            out[j] = cur[i]
            tmp[j] = k[i]
        cur, out = out, cur
        k, tmp = tmp, k
    return cur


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


# ------------------------------------------------------------------------------------------------
# R
# ------------------------------------------------------------------------------------------------
# Gaussian-major within a tile: the tile's list is already in compositing order (camera z of the
# means), so every pixel sees its pairs in list order when the Gaussians are taken one by one and
# each is splatted to the pixels of its box (a pixel outside the 1/255 ellipse fails the power
# test; per-row silhouette spans, as V uses, cost more than they saved: the pixel stage at 224 /
# 518 px went 153 -> 140 / 396 -> 381 ms forward, 185 -> 159 / 564 -> 464 ms backward on the head
# scene). Per-pixel state lives in tile-sized arrays; a pixel is finished (transmittance stored
# negated) when its next pair would drop T below T_MIN, and the tile stops when all its pixels are
# finished. The backward walks the list back to front from
# each pixel's last composited entry, recovering T_i = T_{i+1} / (1 - a_i) (float64).
@njit(cache=True, nogil=True, error_model="numpy")
def _tile_box(t, tiles_x, width, height, tile):
    """(ox, oy, xe, ye): the tile's first and last pixel (inclusive)."""
    ox = (t % tiles_x) * tile
    oy = (t // tiles_x) * tile
    return ox, oy, min(ox + tile, width) - 1, min(oy + tile, height) - 1


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _clip_box(g, boxes, ox, oy, xe, ye):
    """(x0, x1, y0, y1): Gaussian g's pixel box clipped to the tile's pixels ox..xe, oy..ye."""
    return max(boxes[g, 0], ox), min(boxes[g, 1], xe), max(boxes[g, 2], oy), min(boxes[g, 3], ye)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _r_row(g, rows):
    """Gaussian g's packed R row (:mod:`.cpu_project`): mean (x, y), conic (xx, xy, yy), opacity,
    log(ALPHA_MIN / opacity), colour (3), camera z."""
    return (rows[g, 0], rows[g, 1], rows[g, 2], rows[g, 3], rows[g, 4], rows[g, 5], rows[g, 6],
            rows[g, 7], rows[g, 8], rows[g, 9], rows[g, 10])


@njit(cache=True, nogil=True, error_model="numpy")
def _r_alpha(power, o, lvl):
    """(alpha, clamped, exp(power)) of a pair with the given power, or alpha -1 when the pair is
    skipped (power outside [log(ALPHA_MIN / o), 0] or alpha below ALPHA_MIN)."""
    if power > 0.0 or power < lvl:
        return -1.0, False, 0.0
    ex = math.exp(power)
    a = o * ex
    if a > ALPHA_MAX:
        return ALPHA_MAX, True, ex
    if a < ALPHA_MIN:
        return -1.0, False, ex
    return a, False, ex


def r_forward(offsets, gids, boxes, rows, width, height, tiles_x, tile, n_tasks):
    """(H*W, 6) float64: rgb, log T_final, expected depth sum w z, n composited; and (H*W,) int64
    the last composited list entry of every pixel (-1: none), which the backward starts from."""
    out, last = np.zeros((width * height, 6)), np.full(width * height, -1, np.int64)
    _r_forward_into(offsets, gids, boxes, rows, width, height, tiles_x, tile, n_tasks, out, last)
    return out, last


@njit(cache=True, parallel=True, error_model="numpy")
def _r_forward_into(offsets, gids, boxes, rows, width, height, tiles_x, tile, n_tasks, out, last):
    """:func:`r_forward` into the caller's buffers (out zeroed, last at -1)."""
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    npix = tile * tile
    for w in prange(nw):
        tr = np.empty(npix)
        acc = np.empty((npix, 4))
        cnt = np.empty(npix, np.int64)
        lst = np.empty(npix, np.int64)
        for t in range(w, n_tiles, nw):
            e0, e1 = offsets[t], offsets[t + 1]
            if e1 == e0:
                continue
            ox, oy, xe, ye = _tile_box(t, tiles_x, width, height, tile)
            tr[:] = 1.0
            acc[:] = 0.0
            cnt[:] = 0
            lst[:] = -1
            alive = (xe - ox + 1) * (ye - oy + 1)
            for e in range(e0, e1):
                g = gids[e]
                x0, x1, y0, y1 = _clip_box(g, boxes, ox, oy, xe, ye)
                mx, my, ca, cb, cc, o, lvl, f0, f1, f2, f3 = _r_row(g, rows)
                for y in range(y0, y1 + 1):
                    dy = y + 0.5 - my
                    base = (y - oy) * tile - ox
                    for x in range(x0, x1 + 1):
                        p = base + x
                        T = tr[p]
                        if T < 0.0:
                            continue
                        dx = x + 0.5 - mx
                        power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                        a, _, _ = _r_alpha(power, o, lvl)
                        if a < 0.0:
                            continue
                        nxt = T * (1.0 - a)
                        if nxt < T_MIN:
                            tr[p] = -T
                            alive -= 1
                            continue
                        wt = a * T
                        acc[p, 0] += wt * f0
                        acc[p, 1] += wt * f1
                        acc[p, 2] += wt * f2
                        acc[p, 3] += wt * f3
                        tr[p] = nxt
                        cnt[p] += 1
                        lst[p] = e
                if alive == 0:
                    break
            for y in range(oy, ye + 1):
                for x in range(ox, xe + 1):
                    p = (y - oy) * tile + (x - ox)
                    i = y * width + x
                    out[i, 0], out[i, 1], out[i, 2] = acc[p, 0], acc[p, 1], acc[p, 2]
                    out[i, 3], out[i, 4], out[i, 5] = math.log(abs(tr[p])), acc[p, 3], cnt[p]
                    last[i] = lst[p]
    return out, last


@njit(cache=True, parallel=True, error_model="numpy")
def r_backward(offsets, gids, boxes, rows, grad, log_t, last, width, height, tiles_x, tile, buf,
               n_tasks):
    """Per-entry gradients into ``buf`` (P, N_GRAD_R); grad (H*W, 5): d rgb, d log T, d depth;
    log_t, last (H*W,): the forward's final log transmittance and last composited entry."""
    n_tiles = len(offsets) - 1
    nw = max(1, min(n_tiles, n_tasks))
    npix = tile * tile
    for w in prange(nw):
        tr = np.empty(npix)
        acc = np.empty(npix)
        lst = np.empty(npix, np.int64)
        gp = np.empty((npix, 5))
        for t in range(w, n_tiles, nw):
            e0 = offsets[t]
            if offsets[t + 1] == e0:
                continue
            ox, oy, xe, ye = _tile_box(t, tiles_x, width, height, tile)
            lst[:] = -1
            top = -1
            for y in range(oy, ye + 1):
                for x in range(ox, xe + 1):
                    p = (y - oy) * tile + (x - ox)
                    i = y * width + x
                    nz = False
                    for c in range(5):
                        gp[p, c] = grad[i, c]
                        nz = nz or grad[i, c] != 0.0
                    if nz:
                        lst[p] = last[i]
                        top = max(top, last[i])
                    tr[p] = math.exp(log_t[i])
                    acc[p] = 0.0
            for e in range(top, e0 - 1, -1):
                g = gids[e]
                x0, x1, y0, y1 = _clip_box(g, boxes, ox, oy, xe, ye)
                mx, my, ca, cb, cc, o, lvl, f0, f1, f2, f3 = _r_row(g, rows)
                b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = b8 = b9 = 0.0
                for y in range(y0, y1 + 1):
                    py = y + 0.5
                    dy = py - my
                    base = (y - oy) * tile - ox
                    for x in range(x0, x1 + 1):
                        p = base + x
                        if e > lst[p]:
                            continue
                        px = x + 0.5
                        dx = px - mx
                        power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                        a, clamped, ex = _r_alpha(power, o, lvl)
                        if a < 0.0:
                            continue
                        T = tr[p] / (1.0 - a)
                        tr[p] = T
                        wt = a * T
                        gr, gg, gb, glt, gd = gp[p, 0], gp[p, 1], gp[p, 2], gp[p, 3], gp[p, 4]
                        fg = gr * f0 + gg * f1 + gb * f2 + gd * f3
                        ga = T * fg - (acc[p] + glt) / (1.0 - a)
                        acc[p] += wt * fg
                        b6 += wt * gr
                        b7 += wt * gg
                        b8 += wt * gb
                        b9 += wt * gd
                        if clamped:
                            continue
                        b5 += ga * ex
                        gpw = ga * a
                        b0 += gpw * (ca * dx + cb * dy)
                        b1 += gpw * (cc * dy + cb * dx)
                        b2 += gpw * (-0.5 * dx * dx)
                        b3 += gpw * (-dx * dy)
                        b4 += gpw * (-0.5 * dy * dy)
                buf[e, 0], buf[e, 1], buf[e, 2], buf[e, 3], buf[e, 4] = b0, b1, b2, b3, b4
                buf[e, 5], buf[e, 6], buf[e, 7], buf[e, 8], buf[e, 9] = b5, b6, b7, b8, b9


# ------------------------------------------------------------------------------------------------
# V
# ------------------------------------------------------------------------------------------------
# Per tile, the candidate pairs are evaluated Gaussian-major (each Gaussian's M, m0 read once and
# applied to the rays of its span) into per-pixel slots in list order; every pixel then sorts its
# kept pairs by t*. (The t* order of the many Gaussians that overlap at a surface point changes
# from pixel to pixel: measured on a head-like scene, half of the pairs are inverted against the
# order on the tile's centre ray, so no presorting helps.)
@njit(cache=True, nogil=True, error_model="numpy")
def _v_pair(d0, d1, d2, g, rows):
    """(a = M d, c = a x m0) of Gaussian g on the unit ray d."""
    a0 = rows[g, 0] * d0 + rows[g, 1] * d1 + rows[g, 2] * d2
    a1 = rows[g, 3] * d0 + rows[g, 4] * d1 + rows[g, 5] * d2
    a2 = rows[g, 6] * d0 + rows[g, 7] * d1 + rows[g, 8] * d2
    m_0, m_1, m_2 = rows[g, 9], rows[g, 10], rows[g, 11]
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
        m00, m01, m02, m10, m11, m12 = rows[g, 0], rows[g, 1], rows[g, 2], rows[g, 3], rows[g, 4], rows[g, 5]
        m20, m21, m22 = rows[g, 6], rows[g, 7], rows[g, 8]
        m_0, m_1, m_2 = rows[g, 9], rows[g, 10], rows[g, 11]
        o, lev = rows[g, 12], rows[g, 13]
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
def _median(m, sv, pr, t_near):
    """Ray distance where T = 1/2, or -1 when the bracket [t_near, far] does not hold the root."""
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
    if not (lo + reach < sv[2, 0]) and not (_log_t(lo, m, sv, pr, reach)[0] - LOG_HALF > 0.0):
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


def v_forward(offsets, gids, boxes, conics, rows, kvec, near, with_median, width, height, tiles_x, tile,
              n_tasks, saved=None):
    """(H*W, 8) float64: rgb, log T, expected depth (z of the peaks), n, median t, valid.

    ``saved``: a :func:`v_saved_layout` to fill with every pixel's sorted pairs for the backward."""
    out = np.zeros((width * height, 8))
    _v_forward_into(offsets, gids, boxes, conics, rows, kvec, near, with_median, width, height, tiles_x, tile,
                    n_tasks, out, saved is not None, *(_NO_SAVE if saved is None else saved))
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
                    n_tasks, out, save, pairs, region, pix_start, pix_count):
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
                        r += wt * rows[g, 14]
                        gg += wt * rows[g, 15]
                        b += wt * rows[g, 16]
                        dep += wt * sv[2, j]
                    d2 = rays[p, 2]
                    out[i, 0], out[i, 1], out[i, 2] = r, gg, b
                    out[i, 3], out[i, 4], out[i, 5] = math.log(pr[n]), dep * d2, n
                    if with_median and m > 0:
                        tm = _median(m, sv, pr, near / d2)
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
        fg = gr * rows[g, 14] + gg * rows[g, 15] + gb * rows[g, 16] + gd * sv[2, j] * d2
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
            gq = g_a[j] * rows[g, 12] * ex * -0.5
        gts, gpr = g_t[j], g_p[j]
        if gq == 0.0 and gts == 0.0 and gpr == 0.0:
            continue
        # chain (q*, t*, prec) -> (a = M d, m0): with p = |a|^2, c = a x m0,
        # s = a . m0, q = |c|^2 / p, t* = s / p:
        # g_a = 2 a g_p' + m0 g_s + m0 x g_c, g_m0 = a g_s + g_c x a
        a0, a1, a2, c0, c1, c2 = _v_pair(d0, d1, d2, g, rows)
        m_0, m_1, m_2 = rows[g, 9], rows[g, 10], rows[g, 11]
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
                        sv[1, j] = rows[gids[e0 + int(k)], 12]
                        sv[2, j] = pairs[j0 + j, 1]
                        sv[3, j] = pairs[j0 + j, 2]
                        sv[4, j] = pairs[j0 + j, 3]
                    _v_alphas(m, sv[1], sv[4], sv[5])
                    d0, d1, d2 = _unit_ray(x, y, kvec)
                    _v_pixel_backward(i, m, sv, pr, g_a, g_t, g_p, d0, d1, d2, e0, gids, rows, grad, median_t,
                                      valid, min_slope, buf)


def reduce_entries(buf, gids, ids, n):
    """(n, C) float64 per-Gaussian sums of the per-entry rows, summed in entry order (two column
    halves in parallel, each one pass over the rows: the result does not depend on the threads).
    The entries index gathered rows: entry e's Gaussian is ids[gids[e]]."""
    out = np.zeros((n, buf.shape[1]))
    _reduce_entries_into(buf, gids, ids, out)
    return out


@njit(cache=True, parallel=True, error_model="numpy")
def _reduce_entries_into(buf, gids, ids, out):
    """:func:`reduce_entries` into the zeroed ``out``."""
    C = buf.shape[1]
    half = (C + 1) // 2
    for h in prange(2):
        c0, c1 = h * half, min(C, (h + 1) * half)
        for e in range(buf.shape[0]):
            g = ids[gids[e]]
            for c in range(c0, c1):
                out[g, c] += buf[e, c]
    return out


def gather_rows(ids, *arrays):
    """The rows ``ids`` of each 2-D array (numpy allocates, so large outputs get huge pages)."""
    outs = tuple(np.empty((len(ids), a.shape[1]), a.dtype) for a in arrays)
    for a, o in zip(arrays, outs):
        _gather_into(ids, a, o)
    return outs


@njit(cache=True, parallel=True, error_model="numpy")
def _gather_into(ids, src, out):
    for i in prange(len(ids)):
        g = ids[i]
        for c in range(src.shape[1]):
            out[i, c] = src[g, c]
