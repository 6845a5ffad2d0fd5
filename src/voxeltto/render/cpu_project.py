"""Numba per-Gaussian stage of the compiled CPU renderers: the twin of :mod:`.project` + :mod:`.tiles`.

Forward only: for every Gaussian of one view, in one pass and in float64, what
:func:`.project.prepare_view` (sanitising, culling, camera space, SH colour) and, for R,
:func:`.project.ewa_project` compute, packed in one row per Gaussian for the pixel kernels, with
its conservative pixel box (:func:`.tiles.box_v` / :func:`.tiles.box_r`, the same bounds and
margins); :func:`.cpu_kernels.bin_tiles` makes the per-tile lists from them. The backward pass
of this stage is the torch reference's autograd (:mod:`.cpu` recomputes it there), so the
formulas here only have to agree with :mod:`.project` in value, which the tests check.

Packed rows. V (N, 17): whitening M = S^-1 R_g^T (9, row-major), m0 = M mu (3), opacity,
level = 2 log(opacity / ALPHA_MIN) (q* above it cannot reach ALPHA_MIN), colour (3).
R (N, 11): means2d (2), conic (xx, xy, yy), opacity, log(ALPHA_MIN / opacity), colour (3), z.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..core.sh import SH_C0, SH_C1, SH_C2, SH_C3
from .project import ALPHA_MIN, EPS2D
from .tiles import _MARGIN_PX

__all__ = ["prepare_v", "prepare_r", "V_COLS", "R_COLS"]

V_COLS = 17
R_COLS = 11
C2 = tuple(float(c) for c in SH_C2)
C3 = tuple(float(c) for c in SH_C3)
MIN_SCALE = 1e-6


@njit(cache=True, nogil=True, error_model="numpy")
def _finite_row(g, means, quats, scales, opacities, sh):
    ok = math.isfinite(opacities[g])
    for j in range(3):
        ok = ok and math.isfinite(means[g, j]) and math.isfinite(scales[g, j])
    for j in range(4):
        ok = ok and math.isfinite(quats[g, j])
    for k in range(sh.shape[1]):
        for c in range(3):
            ok = ok and math.isfinite(sh[g, k, c])
    return ok


@njit(cache=True, nogil=True, error_model="numpy")
def _level(o):
    """Mahalanobis radius^2 of the 1/255 contour, enlarged as :func:`.tiles._level` does."""
    return 2.0 * math.log(max(o / ALPHA_MIN, 1.0)) * 1.001 + 1e-3


@njit(cache=True, nogil=True, error_model="numpy")
def _pixel_range(lo, hi, size):
    """Inclusive pixel indices whose centres can lie in [lo, hi] (i1 < i0: empty), as tiles.py."""
    if lo != lo:  # NaN, as torch.nan_to_num(nan=-1e9) in tiles.py
        lo = -1e9
    if hi != hi:
        hi = 1e9
    lo = min(max(lo, -1e9), 1e9)
    hi = min(max(hi, -1e9), 1e9)
    i0 = int(min(max(math.floor(lo - 0.5 - _MARGIN_PX), 0), size - 1))
    i1 = int(min(max(math.ceil(hi - 0.5 + _MARGIN_PX), -1), size - 1))
    if hi - 0.5 + _MARGIN_PX < 0 or lo - 0.5 - _MARGIN_PX > size - 1:
        i1 = i0 - 1
    return i0, i1


@njit(cache=True, nogil=True, error_model="numpy")
def _gaussian_camera(g, means, quats, scales, w2c, mc, rg, s):
    """Camera-space mean mc (3), R_g = R_cam R_q (3x3) and the clamped scales s of Gaussian g,
    written into the caller's scratch arrays (no allocation per Gaussian)."""
    for i in range(3):
        mc[i] = w2c[i, 0] * means[g, 0] + w2c[i, 1] * means[g, 1] + w2c[i, 2] * means[g, 2] + w2c[i, 3]
    w, x, y, z = quats[g, 0], quats[g, 1], quats[g, 2], quats[g, 3]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n > 1e-12:
        w, x, y, z = w / n, x / n, y / n, z / n
    else:
        w, x, y, z = 1.0, 0.0, 0.0, 0.0
    q00, q01, q02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    q10, q11, q12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    q20, q21, q22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    for i in range(3):
        r0, r1, r2 = w2c[i, 0], w2c[i, 1], w2c[i, 2]
        rg[i, 0] = r0 * q00 + r1 * q10 + r2 * q20
        rg[i, 1] = r0 * q01 + r1 * q11 + r2 * q21
        rg[i, 2] = r0 * q02 + r1 * q12 + r2 * q22
    for j in range(3):
        s[j] = max(abs(scales[g, j]), MIN_SCALE)


@njit(cache=True, nogil=True, error_model="numpy")
def _covariance(rg, s, cov):
    for i in range(3):
        for j in range(3):
            cov[i, j] = (rg[i, 0] * rg[j, 0] * s[0] * s[0] + rg[i, 1] * rg[j, 1] * s[1] * s[1]
                         + rg[i, 2] * rg[j, 2] * s[2] * s[2])


@njit(cache=True, nogil=True, error_model="numpy")
def _colour(g, means, sh, degree, center, out, col0):
    """3DGS SH colour towards the mean (max(0, sum sh_k Y_k(d) + 1/2)) into out[g, col0:col0+3]."""
    dx, dy, dz = means[g, 0] - center[0], means[g, 1] - center[1], means[g, 2] - center[2]
    n = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
    x, y, z = dx / n, dy / n, dz / n
    xx, yy, zz = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    for c in range(3):
        v = 0.5 + SH_C0 * sh[g, 0, c]
        if degree >= 1:
            v += -SH_C1 * y * sh[g, 1, c] + SH_C1 * z * sh[g, 2, c] - SH_C1 * x * sh[g, 3, c]
            if degree >= 2:
                v += (C2[0] * xy * sh[g, 4, c] + C2[1] * yz * sh[g, 5, c]
                      + C2[2] * (2 * zz - xx - yy) * sh[g, 6, c] + C2[3] * xz * sh[g, 7, c]
                      + C2[4] * (xx - yy) * sh[g, 8, c])
                if degree >= 3:
                    v += (C3[0] * y * (3 * xx - yy) * sh[g, 9, c] + C3[1] * xy * z * sh[g, 10, c]
                          + C3[2] * y * (4 * zz - xx - yy) * sh[g, 11, c]
                          + C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[g, 12, c]
                          + C3[4] * x * (4 * zz - xx - yy) * sh[g, 13, c]
                          + C3[5] * z * (xx - yy) * sh[g, 14, c] + C3[6] * x * (xx - 3 * yy) * sh[g, 15, c])
        out[g, col0 + c] = max(v, 0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def _blocks(n):
    """Contiguous Gaussian ranges, one task each (scratch arrays are allocated per range)."""
    nb = max(1, min(256, n // 1024))
    return nb, (n + nb - 1) // nb


@njit(cache=True, nogil=True, error_model="numpy")
def _centre(w2c):
    """Camera centre -R^T t of a w2c."""
    center = np.empty(3)
    for i in range(3):
        center[i] = -(w2c[0, i] * w2c[0, 3] + w2c[1, i] * w2c[1, 3] + w2c[2, i] * w2c[2, 3])
    return center


@njit(cache=True, nogil=True, error_model="numpy")
def _visible(g, means, quats, scales, opacities, sh, w2c, near, far, mc, rg, s, boxes):
    """Clamped opacity of Gaussian g, with mc, rg, s filled (:func:`_gaussian_camera`), or -1 when
    project.prepare_view culls it (non-finite row, z outside (near, far), opacity below 1/255);
    its box starts empty either way."""
    boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = 0, -1, 0, -1
    if not _finite_row(g, means, quats, scales, opacities, sh):
        return -1.0
    o = min(max(opacities[g], 0.0), 1.0)
    _gaussian_camera(g, means, quats, scales, w2c, mc, rg, s)
    if not (mc[2] > near and mc[2] < far and o * 255.0 >= 1.0):
        return -1.0
    return o


@njit(cache=True, nogil=True, error_model="numpy")
def _silhouette_v(g, rows, lev, conics):
    """The rays d = (u, v, 1) whose q* <= lev: d^T Q d <= 0 with
    Q = (|m0|^2 - lev) M^T M - (M^T m0)(M^T m0)^T (from |M d x m0|^2 <= lev |M d|^2). Flagged only
    when the camera centre is outside the contour (|m0|^2 > lev); otherwise the box is used."""
    m2 = rows[g, 9] ** 2 + rows[g, 10] ** 2 + rows[g, 11] ** 2
    if not (m2 > lev * (1.0 + 1e-6)):
        return
    w = np.zeros(3)
    G = np.zeros((3, 3))
    for j in range(3):
        for i in range(3):
            w[j] += rows[g, 3 * i + j] * rows[g, 9 + i]
    for j in range(3):
        for k in range(3):
            for i in range(3):
                G[j, k] += rows[g, 3 * i + j] * rows[g, 3 * i + k]
    f = m2 - lev
    conics[g, 0] = 1.0
    conics[g, 1] = f * G[0, 0] - w[0] * w[0]
    conics[g, 2] = f * G[0, 1] - w[0] * w[1]
    conics[g, 3] = f * G[1, 1] - w[1] * w[1]
    conics[g, 4] = f * G[0, 2] - w[0] * w[2]
    conics[g, 5] = f * G[1, 2] - w[1] * w[2]
    conics[g, 6] = f * G[2, 2] - w[2] * w[2]


@njit(cache=True, parallel=True, error_model="numpy")
def prepare_v(means, quats, scales, opacities, sh, degree, w2c, kmat, near, far, width, height):
    """Packed V rows (N, 17) float64, pixel boxes (N, 4) int64 (x0, x1, y0, y1; empty x1 < x0) and
    silhouette conics (N, 7) (:func:`.cpu_kernels._row_span`, normalised image coordinates)."""
    n = means.shape[0]
    rows = np.zeros((n, V_COLS))
    conics = np.zeros((n, 7))
    boxes = np.zeros((n, 4), np.int64)
    center = _centre(w2c)
    fx, fy, cx, cy = kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2]
    nb, step = _blocks(n)
    for blk in prange(nb):
        mc, rg, s, cov = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3))
        for g in range(blk * step, min(n, (blk + 1) * step)):
            o = _visible(g, means, quats, scales, opacities, sh, w2c, near, far, mc, rg, s, boxes)
            if o < 0.0:
                continue
            # whitening M = S^-1 R_g^T, m0 = M mu; covariance R_g S^2 R_g^T
            for r in range(3):
                acc = 0.0
                for c in range(3):
                    rows[g, 3 * r + c] = rg[c, r] / s[r]
                    acc += rows[g, 3 * r + c] * mc[c]
                rows[g, 9 + r] = acc
            rows[g, 12] = o
            rows[g, 13] = 2.0 * math.log(o / ALPHA_MIN) + 1e-6
            _colour(g, means, sh, degree, center, rows, 14)
            _covariance(rg, s, cov)
            # box of the silhouette of the 1/255 ellipsoid (tiles.box_v): C = lev Sigma - mu mu^T
            lev = _level(o)
            _silhouette_v(g, rows, lev, conics)
            c11 = lev * cov[0, 0] - mc[0] * mc[0]
            c22 = lev * cov[1, 1] - mc[1] * mc[1]
            c13 = lev * cov[0, 2] - mc[0] * mc[2]
            c23 = lev * cov[1, 2] - mc[1] * mc[2]
            c33 = lev * cov[2, 2] - mc[2] * mc[2]
            if c33 < 0.0:
                dxr = math.sqrt(max(c13 * c13 - c11 * c33, 0.0))
                dyr = math.sqrt(max(c23 * c23 - c22 * c33, 0.0))
                ux0, ux1 = (c13 + dxr) / c33, (c13 - dxr) / c33
                uy0, uy1 = (c23 + dyr) / c33, (c23 - dyr) / c33
                px0, px1 = fx * min(ux0, ux1) + cx, fx * max(ux0, ux1) + cx
                py0, py1 = fy * min(uy0, uy1) + cy, fy * max(uy0, uy1) + cy
            else:
                # unbounded silhouette: the image, unless the bounding box is beyond a frustum side
                outside = False
                for axis in range(2):
                    f = fx if axis == 0 else fy
                    c = cx if axis == 0 else cy
                    size = width if axis == 0 else height
                    e_a = math.sqrt(max(lev * cov[axis, axis], 0.0))
                    e_z = math.sqrt(max(lev * cov[2, 2], 0.0))
                    for side in range(2):
                        sign = 1.0 if side == 0 else -1.0
                        u = (size + _MARGIN_PX - c) / f if side == 0 else (-_MARGIN_PX - c) / f
                        nx, nz = sign, -sign * u
                        lo_a, hi_a = mc[axis] - e_a, mc[axis] + e_a
                        lo_z, hi_z = mc[2] - e_z, mc[2] + e_z
                        mval = min(nx * lo_a, nx * hi_a) + min(nz * lo_z, nz * hi_z)
                        if mval > 0.0:
                            outside = True
                if outside:
                    continue
                px0, px1, py0, py1 = -1e9, 1e9, -1e9, 1e9
            x0, x1 = _pixel_range(px0, px1, width)
            y0, y1 = _pixel_range(py0, py1, height)
            boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = x0, x1, y0, y1
    return rows, boxes, conics


@njit(cache=True, parallel=True, error_model="numpy")
def prepare_r(means, quats, scales, opacities, sh, degree, w2c, kmat, near, far, width, height):
    """Packed R rows (N, 11) float64, pixel boxes (N, 4) int64 and silhouette conics (N, 7) in pixel
    coordinates (gsplat-classic EWA, as project.py)."""
    n = means.shape[0]
    rows = np.zeros((n, R_COLS))
    conics = np.zeros((n, 7))
    boxes = np.zeros((n, 4), np.int64)
    center = _centre(w2c)
    fx, fy, cx, cy = kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    nb, step = _blocks(n)
    for blk in prange(nb):
        mc, rg, s, cov = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3))
        for g in range(blk * step, min(n, (blk + 1) * step)):
            o = _visible(g, means, quats, scales, opacities, sh, w2c, near, far, mc, rg, s, boxes)
            if o < 0.0:
                continue
            _covariance(rg, s, cov)
            zc = max(mc[2], 1e-6)
            u = min(max(mc[0] / zc, -(cx / fx + 0.3 * tan_x)), (width - cx) / fx + 0.3 * tan_x)
            v = min(max(mc[1] / zc, -(cy / fy + 0.3 * tan_y)), (height - cy) / fy + 0.3 * tan_y)
            j00, j02 = fx / zc, -fx * u / zc
            j11, j12 = fy / zc, -fy * v / zc
            # J cov J^T with J = [[j00, 0, j02], [0, j11, j12]]
            a = j00 * (j00 * cov[0, 0] + j02 * cov[0, 2]) + j02 * (j00 * cov[2, 0] + j02 * cov[2, 2]) + EPS2D
            b = j00 * (j11 * cov[0, 1] + j12 * cov[0, 2]) + j02 * (j11 * cov[2, 1] + j12 * cov[2, 2])
            c = j11 * (j11 * cov[1, 1] + j12 * cov[1, 2]) + j12 * (j11 * cov[2, 1] + j12 * cov[2, 2]) + EPS2D
            det = max(a * c - b * b, 1e-12)
            mx, my = fx * mc[0] / zc + cx, fy * mc[1] / zc + cy
            rows[g, 0], rows[g, 1] = mx, my
            rows[g, 2], rows[g, 3], rows[g, 4] = c / det, -b / det, a / det
            rows[g, 5] = o
            rows[g, 6] = math.log(ALPHA_MIN / o) - 1e-6
            _colour(g, means, sh, degree, center, rows, 7)
            rows[g, 10] = mc[2]
            lev = _level(o)
            # silhouette conic in pixels: 1/2 dx^T conic dx <= lev / 2 (the box's contour)
            ca, cb, cc = c / det, -b / det, a / det
            conics[g, 0], conics[g, 1], conics[g, 2], conics[g, 3] = 1.0, 0.5 * ca, 0.5 * cb, 0.5 * cc
            conics[g, 4] = -0.5 * (ca * mx + cb * my)
            conics[g, 5] = -0.5 * (cb * mx + cc * my)
            conics[g, 6] = 0.5 * (ca * mx * mx + 2.0 * cb * mx * my + cc * my * my) - 0.5 * lev
            ex, ey = math.sqrt(lev * max(a, 0.0)), math.sqrt(lev * max(c, 0.0))
            x0, x1 = _pixel_range(mx - ex, mx + ex, width)
            y0, y1 = _pixel_range(my - ey, my + ey, height)
            boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = x0, x1, y0, y1
    return rows, boxes, conics
