"""The R (3DGS rasterization) pixel kernels, forward and backward.

Gaussian-major within a tile: the tile's list is already in compositing order (camera z of the
means), so every pixel sees its pairs in list order when the Gaussians are taken one by one and
each is splatted to the pixels of its box (a pixel outside the 1/255 ellipse fails the power
test; per-row silhouette spans, as V uses, cost more than they saved: the pixel stage at 224 /
518 px went 153 -> 140 / 396 -> 381 ms forward, 185 -> 159 / 564 -> 464 ms backward on the head
scene). Per-pixel state lives in tile-sized arrays; a pixel is finished (transmittance stored
negated) when its next pair would drop T below T_MIN, and the tile stops when all its pixels are
finished. The backward walks the list back to front from each pixel's last composited entry,
recovering T_i = T_{i+1} / (1 - a_i) (float64).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..project import ALPHA_MAX, ALPHA_MIN, T_MIN
from .rows import R_CXX, R_CXY, R_CYY, R_LOG_LEVEL, R_MX, R_MY, R_OPACITY, R_RGB, R_Z
from .tiles import _clip_box, _tile_box

__all__ = ["N_GRAD_R", "r_backward", "r_forward"]

N_GRAD_R = 10

@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _r_row(g, rows):
    """Gaussian g's packed R row (:mod:`.cpu_project`): mean (x, y), conic (xx, xy, yy), opacity,
    log(ALPHA_MIN / opacity), colour (3), camera z."""
    return (rows[g, R_MX], rows[g, R_MY], rows[g, R_CXX], rows[g, R_CXY], rows[g, R_CYY], rows[g, R_OPACITY],
            rows[g, R_LOG_LEVEL], rows[g, R_RGB], rows[g, R_RGB + 1], rows[g, R_RGB + 2], rows[g, R_Z])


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
