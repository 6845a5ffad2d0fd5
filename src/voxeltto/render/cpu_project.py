"""Numba per-Gaussian stage of the compiled CPU renderers: the twin of :mod:`.project` + :mod:`.tiles`.

Forward: for every Gaussian of one view, in one pass and in float64, what
:func:`.project.prepare_view` (sanitising, culling, camera space, SH colour) and, for R,
:func:`.project.ewa_project` compute, packed in one row per Gaussian for the pixel kernels, with
its conservative pixel box (:func:`.tiles.box_v` / :func:`.tiles.box_r`, the same bounds and
margins); :func:`.cpu_kernels.bin_tiles` makes the per-tile lists from them. Backward
(:func:`vjp_r`, :func:`vjp_v`): the hand-derived vector-Jacobian product of the same stage from
the packed rows' gradients to the parameters' (the camera fixed), with torch's conventions at the
clamps; the tests hold values and gradients to :mod:`.project` and its autograd.

Packed rows. V (N, 17): whitening M = S^-1 R_g^T (9, row-major), m0 = M mu (3), opacity,
level = 2 log(opacity / ALPHA_MIN) (a pair is kept when q* <= level, i.e. alpha >= ALPHA_MIN), colour (3).
R (N, 11): means2d (2), conic (xx, xy, yy), opacity, log(ALPHA_MIN / opacity), colour (3), z.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..core.sh import SH_C0, SH_C1, SH_C2, SH_C3
from .cpu_kernels.rows import (
    R_COLS,
    R_CXX,
    R_CXY,
    R_CYY,
    R_LOG_LEVEL,
    R_MX,
    R_MY,
    R_OPACITY,
    R_RGB,
    R_Z,
    V_COLS,
    V_LEVEL,
    V_M,
    V_M0,
    V_OPACITY,
    V_RGB,
)
from .project import ALPHA_MIN, EPS2D
from .tiles import _MARGIN_PX

__all__ = ["prepare_v", "prepare_r", "V_COLS", "R_COLS"]

# INLINE: the helpers run once per Gaussian are inlined at numba's IR level (inline="always").
# As calls they cost ~100 ns each (their array arguments): prepare_r at 300 k Gaussians took 92 ms
# with them as calls, 50 ms inlined (one thread). LLVM already inlines the pixel kernels' helpers.
C2 = tuple(float(c) for c in SH_C2)
C3 = tuple(float(c) for c in SH_C3)
MIN_SCALE = 1e-6


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _finite_row(g, means, quats, scales, opacities, sh):
    """Whether every parameter of Gaussian g is finite (branch-free: x * 0 is 0 for a finite x and
    NaN for an infinite or NaN one, so the sum is 0 exactly when all are finite)."""
    z = opacities[g] * 0.0
    for j in range(3):
        z += means[g, j] * 0.0 + scales[g, j] * 0.0
    for j in range(4):
        z += quats[g, j] * 0.0
    for k in range(sh.shape[1]):
        for c in range(3):
            z += sh[g, k, c] * 0.0
    return z == 0.0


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


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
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


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _covariance(rg, s, cov):
    for i in range(3):
        for j in range(3):
            cov[i, j] = (rg[i, 0] * rg[j, 0] * s[0] * s[0] + rg[i, 1] * rg[j, 1] * s[1] * s[1]
                         + rg[i, 2] * rg[j, 2] * s[2] * s[2])


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _sh_basis(g, means, center, degree, basis):
    """3DGS SH basis Y_k(d) (k < (degree + 1)^2) at the unit direction d from the camera centre to
    Gaussian g's mean, into basis; returns d and |mu - c| (d = 0-safe as project.prepare_view)."""
    dx, dy, dz = means[g, 0] - center[0], means[g, 1] - center[1], means[g, 2] - center[2]
    nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
    n = max(nrm, 1e-12)
    x, y, z = dx / n, dy / n, dz / n
    xx, yy, zz = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    basis[0] = SH_C0
    if degree >= 1:
        basis[1], basis[2], basis[3] = -SH_C1 * y, SH_C1 * z, -SH_C1 * x
    if degree >= 2:
        basis[4], basis[5] = C2[0] * xy, C2[1] * yz
        basis[6], basis[7], basis[8] = C2[2] * (2 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)
    if degree >= 3:
        basis[9], basis[10] = C3[0] * y * (3 * xx - yy), C3[1] * xy * z
        basis[11], basis[12] = C3[2] * y * (4 * zz - xx - yy), C3[3] * z * (2 * zz - 3 * xx - 3 * yy)
        basis[13], basis[14] = C3[4] * x * (4 * zz - xx - yy), C3[5] * z * (xx - yy)
        basis[15] = C3[6] * x * (xx - 3 * yy)
    return x, y, z, nrm


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _colour(g, means, sh, degree, center, out, col0, basis):
    """3DGS SH colour towards the mean (max(0, sum sh_k Y_k(d) + 1/2)) into out[g, col0:col0+3]
    (basis: (16,) scratch)."""
    _sh_basis(g, means, center, degree, basis)
    for c in range(3):
        v = 0.5
        for k in range((degree + 1) * (degree + 1)):
            v += basis[k] * sh[g, k, c]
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


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _visible(g, means, quats, scales, opacities, sh, w2c, near, far, mc, rg, s, boxes, rows, o_col):
    """Clamped opacity of Gaussian g, with mc, rg, s filled (:func:`_gaussian_camera`), or -1 when
    project.prepare_view culls it (non-finite row, z outside (near, far), opacity below 1/255).
    Either way its box starts empty and its packed opacity rows[g, o_col] at 0 (the buffers are not
    zeroed: a culled row holds nothing else)."""
    boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = 0, -1, 0, -1
    rows[g, o_col] = 0.0
    if not _finite_row(g, means, quats, scales, opacities, sh):
        return -1.0
    o = min(max(opacities[g], 0.0), 1.0)
    _gaussian_camera(g, means, quats, scales, w2c, mc, rg, s)
    if not (mc[2] > near and mc[2] < far and o * 255.0 >= 1.0):
        return -1.0
    return o


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _silhouette_v(g, rows, lev, conics):
    """The rays d = (u, v, 1) whose q* <= lev: d^T Q d <= 0 with
    Q = (|m0|^2 - lev) M^T M - (M^T m0)(M^T m0)^T (from |M d x m0|^2 <= lev |M d|^2). Flagged only
    when the camera centre is outside the contour (|m0|^2 > lev); otherwise the box is used."""
    m2 = rows[g, V_M0] ** 2 + rows[g, V_M0 + 1] ** 2 + rows[g, V_M0 + 2] ** 2
    if not (m2 > lev * (1.0 + 1e-6)):
        return
    # w = M^T m0 and G = M^T M (M row-major in rows[g, 0:9])
    w0 = (rows[g, V_M] * rows[g, V_M0] + rows[g, V_M + 3] * rows[g, V_M0 + 1]
          + rows[g, V_M + 6] * rows[g, V_M0 + 2])
    w1 = (rows[g, V_M + 1] * rows[g, V_M0] + rows[g, V_M + 4] * rows[g, V_M0 + 1]
          + rows[g, V_M + 7] * rows[g, V_M0 + 2])
    w2 = (rows[g, V_M + 2] * rows[g, V_M0] + rows[g, V_M + 5] * rows[g, V_M0 + 1]
          + rows[g, V_M + 8] * rows[g, V_M0 + 2])
    f = m2 - lev
    conics[g, 0] = 1.0
    conics[g, 1] = f * _gram(rows, g, 0, 0) - w0 * w0
    conics[g, 2] = f * _gram(rows, g, 0, 1) - w0 * w1
    conics[g, 3] = f * _gram(rows, g, 1, 1) - w1 * w1
    conics[g, 4] = f * _gram(rows, g, 0, 2) - w0 * w2
    conics[g, 5] = f * _gram(rows, g, 1, 2) - w1 * w2
    conics[g, 6] = f * _gram(rows, g, 2, 2) - w2 * w2


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _gram(rows, g, j, k):
    """(M^T M)[j, k] of the whitening matrix in rows[g, 0:9]."""
    return (rows[g, V_M + j] * rows[g, V_M + k] + rows[g, V_M + 3 + j] * rows[g, V_M + 3 + k]
            + rows[g, V_M + 6 + j] * rows[g, V_M + 6 + k])


def _buffers(n, cols):
    """rows (n, cols), boxes (n, 4) int64, uninitialised, from numpy.

    numpy asks the kernel for transparent huge pages on large blocks (Linux); numba's own
    ``np.empty`` does not, and first touching 4 KB pages cost ~20 ms per 50 MB here (2-core VM),
    a fifth of the per-Gaussian stage. The per-Gaussian and per-pixel outputs of every kernel
    therefore come from numpy (the tile lists and per-tile scratch are smaller and stay numba's)."""
    return np.empty((n, cols)), np.empty((n, 4), np.int64)


def _grad_buffers(means, quats, scales, opacities, sh):
    """Zeroed gradients of the parameters, in their dtypes (numpy: see :func:`_buffers`)."""
    return tuple(np.zeros(a.shape, a.dtype) for a in (means, quats, scales, opacities, sh))


def prepare_v(means, quats, scales, opacities, sh, degree, w2c, kmat, near, far, width, height):
    """Packed V rows (N, 17) float64, pixel boxes (N, 4) int64 (x0, x1, y0, y1; empty x1 < x0) and
    silhouette conics (N, 7) (:func:`.cpu_kernels._row_span`, normalised image coordinates).
    The buffers come from numpy (see :func:`_buffers`); a culled row holds only what _visible sets."""
    rows, boxes = _buffers(means.shape[0], V_COLS)
    conics = np.empty((means.shape[0], 7))  # flag 0 (no spans) unless _silhouette_v sets it
    _prepare_v_into(means, quats, scales, opacities, sh, degree, w2c, kmat, near, far, width, height,
                    rows, boxes, conics)
    return rows, boxes, conics


@njit(cache=True, parallel=True, error_model="numpy")
def _prepare_v_into(means, quats, scales, opacities, sh, degree, w2c, kmat, near, far, width, height,
                    rows, boxes, conics):
    """:func:`prepare_v` into the caller's buffers."""
    n = means.shape[0]
    center = _centre(w2c)
    fx, fy, cx, cy = kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2]
    nb, step = _blocks(n)
    for blk in prange(nb):
        mc, rg, s, cov, basis = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(16)
        for g in range(blk * step, min(n, (blk + 1) * step)):
            conics[g, 0] = 0.0
            o = _visible(g, means, quats, scales, opacities, sh, w2c, near, far, mc, rg, s, boxes, rows,
                         V_OPACITY)
            if o < 0.0:
                continue
            # whitening M = S^-1 R_g^T, m0 = M mu; covariance R_g S^2 R_g^T
            for r in range(3):
                acc = 0.0
                for c in range(3):
                    rows[g, V_M + 3 * r + c] = rg[c, r] / s[r]
                    acc += rows[g, V_M + 3 * r + c] * mc[c]
                rows[g, V_M0 + r] = acc
            rows[g, V_OPACITY] = o
            rows[g, V_LEVEL] = 2.0 * math.log(o / ALPHA_MIN)  # keep test: q* <= level (alpha >= ALPHA_MIN)
            _colour(g, means, sh, degree, center, rows, V_RGB, basis)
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


@njit(cache=True, nogil=True, error_model="numpy")
def _uv_limits(kmat, width, height):
    """(u_lo, u_hi, v_lo, v_hi): the clamp of x/z, y/z in the EWA Jacobian (project.ewa_project)."""
    fx, fy, cx, cy = kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    return (-(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x,
            -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _ewa(mc, cov, fx, fy, lim, j0, j1, sj0, sj1):
    """gsplat-classic EWA of one Gaussian (project.ewa_project): the Jacobian rows J0, J1 at the
    clamped (u, v), Sigma J0 and Sigma J1 into j0, j1, sj0, sj1; returns (z, u, v) and the dilated
    2D covariance entries (a, b, c) of J Sigma J^T + EPS2D I (z clamped at 1e-6, u, v clamped)."""
    zc = max(mc[2], 1e-6)
    u = min(max(mc[0] / zc, lim[0]), lim[1])
    v = min(max(mc[1] / zc, lim[2]), lim[3])
    j0[0], j0[1], j0[2] = fx / zc, 0.0, -fx * u / zc
    j1[0], j1[1], j1[2] = 0.0, fy / zc, -fy * v / zc
    for i in range(3):
        sj0[i] = cov[i, 0] * j0[0] + cov[i, 1] * j0[1] + cov[i, 2] * j0[2]
        sj1[i] = cov[i, 0] * j1[0] + cov[i, 1] * j1[1] + cov[i, 2] * j1[2]
    a = j0[0] * sj0[0] + j0[1] * sj0[1] + j0[2] * sj0[2] + EPS2D
    b = j0[0] * sj1[0] + j0[1] * sj1[1] + j0[2] * sj1[2]
    c = j1[0] * sj1[0] + j1[1] * sj1[1] + j1[2] * sj1[2] + EPS2D
    return zc, u, v, a, b, c


def prepare_r(means, quats, scales, opacities, sh, degree, w2c, kmat, near, far, width, height):
    """Packed R rows (N, 11) float64 and pixel boxes (N, 4) int64 (gsplat-classic EWA, as
    project.py); buffers as :func:`prepare_v`. R needs no silhouette spans: its per-pair test is one
    quadratic form, cheaper than a row's span (:func:`.cpu_kernels.r_forward`)."""
    rows, boxes = _buffers(means.shape[0], R_COLS)
    _prepare_r_into(means, quats, scales, opacities, sh, degree, w2c, kmat, near, far, width, height,
                    rows, boxes)
    return rows, boxes


@njit(cache=True, parallel=True, error_model="numpy")
def _prepare_r_into(means, quats, scales, opacities, sh, degree, w2c, kmat, near, far, width, height,
                    rows, boxes):
    """:func:`prepare_r` into the caller's buffers."""
    n = means.shape[0]
    center = _centre(w2c)
    fx, fy, cx, cy = kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2]
    lim = _uv_limits(kmat, width, height)
    nb, step = _blocks(n)
    for blk in prange(nb):
        mc, rg, s, cov, basis = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(16)
        j0, j1, sj0, sj1 = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        for g in range(blk * step, min(n, (blk + 1) * step)):
            o = _visible(g, means, quats, scales, opacities, sh, w2c, near, far, mc, rg, s, boxes, rows,
                         R_OPACITY)
            if o < 0.0:
                continue
            _covariance(rg, s, cov)
            zc, _, _, a, b, c = _ewa(mc, cov, fx, fy, lim, j0, j1, sj0, sj1)
            det = max(a * c - b * b, 1e-12)
            mx, my = fx * mc[0] / zc + cx, fy * mc[1] / zc + cy
            rows[g, R_MX], rows[g, R_MY] = mx, my
            rows[g, R_CXX], rows[g, R_CXY], rows[g, R_CYY] = c / det, -b / det, a / det
            rows[g, R_OPACITY] = o
            rows[g, R_LOG_LEVEL] = math.log(ALPHA_MIN / o) - 1e-6
            _colour(g, means, sh, degree, center, rows, R_RGB, basis)
            rows[g, R_Z] = mc[2]
            lev = _level(o)
            ex, ey = math.sqrt(lev * max(a, 0.0)), math.sqrt(lev * max(c, 0.0))
            x0, x1 = _pixel_range(mx - ex, mx + ex, width)
            y0, y1 = _pixel_range(my - ey, my + ey, height)
            boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = x0, x1, y0, y1
    return rows, boxes
