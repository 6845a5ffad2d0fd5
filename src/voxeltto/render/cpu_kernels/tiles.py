"""Tile work of both pixel kernels: the sorts, the tile lists (binning), the depth order, tile
and box arithmetic, and the per-Gaussian reductions of per-entry gradients."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = ["bin_tiles", "depth_order", "gather_rows", "reduce_entries"]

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
def _tile_box(t, tiles_x, width, height, tile):
    """(ox, oy, xe, ye): the tile's first and last pixel (inclusive)."""
    ox = (t % tiles_x) * tile
    oy = (t // tiles_x) * tile
    return ox, oy, min(ox + tile, width) - 1, min(oy + tile, height) - 1


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _clip_box(g, boxes, ox, oy, xe, ye):
    """(x0, x1, y0, y1): Gaussian g's pixel box clipped to the tile's pixels ox..xe, oy..ye."""
    return max(boxes[g, 0], ox), min(boxes[g, 1], xe), max(boxes[g, 2], oy), min(boxes[g, 3], ye)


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
