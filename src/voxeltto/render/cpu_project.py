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

__all__ = ["prepare_v", "prepare_r", "vjp_v", "vjp_r", "V_COLS", "R_COLS"]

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


# ------------------------------------------------------------------------------------------------
# Backward: the vector-Jacobian product of the per-Gaussian stage
# ------------------------------------------------------------------------------------------------
# Hand-derived, in float64, for the parameters (means, quats, scales, opacities, sh) with the
# camera fixed; it is the derivative of :func:`.project.prepare_view` / :func:`.project.ewa_project`
# with torch's conventions at the clamps (clamp, clamp_min: the gradient passes where the input is
# inside the closed range; abs: sign, 0 at 0; minimum/maximum: the gradient goes to the argument
# that is taken). Non-finite rows, culled rows and rows without an upstream gradient get zeros.
#
# Shared chain, with mc = R_c mu + t, R_g = R_c R(q^), q^ = q / |q|, s = max(|scale|, MIN_SCALE):
#   g_mu = R_c^T g_mc + (I - d d^T) g_d / |mu - c|   (d: unit direction of the SH colour)
#   g_q = (g_q^ - q^ (q^ . g_q^)) / |q|,   g_q^ = dR(q^)/dq^ contracted with R_c^T g_Rg
#   g_scale = g_s sign(scale) [|scale| >= MIN_SCALE]
# V: M[r, c] = R_g[c, r] / s[r], m0 = M mc; with g_M' = g_M + g_m0 mc^T:
#   g_mc = M^T g_m0,  g_Rg[c, r] = g_M'[r, c] / s[r],  g_s[r] = -sum_c g_M'[r, c] M[r, c] / s[r].
# R (EWA): cov2d = J Sigma J^T + eps I (entries a, b, c), Sigma = A A^T with A = R_g diag(s):
#   g_Sigma = g_a J0 J0^T + g_b J0 J1^T + g_c J1 J1^T,  g_A = (g_Sigma + g_Sigma^T) A,
#   g_J0 = 2 g_a Sigma J0 + g_b Sigma J1,  g_J1 = g_b Sigma J0 + 2 g_c Sigma J1,
#   then J's entries (fx/z, -fx u/z, fy/z, -fy v/z) and the means2d to (x, y, z).
@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _colour_vjp(g, means, sh, degree, center, gcol, g_sh, g_mu, scr):
    """SH colour of Gaussian g: writes g_sh[g] and adds the direction's part to g_mu (3,);
    scr (5, 16) is scratch (basis, its x, y, z derivatives (d Y_k / d d), masked colour gradient)."""
    nb = (degree + 1) * (degree + 1)
    basis, dbx, dby, dbz, gc = scr[0], scr[1], scr[2], scr[3], scr[4]
    x, y, z, nrm = _sh_basis(g, means, center, degree, basis)
    xx, yy, zz = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    for k in range(nb):
        dbx[k] = dby[k] = dbz[k] = 0.0
    if degree >= 1:
        dby[1], dbz[2], dbx[3] = -SH_C1, SH_C1, -SH_C1
    if degree >= 2:
        dbx[4], dby[4] = C2[0] * y, C2[0] * x
        dby[5], dbz[5] = C2[1] * z, C2[1] * y
        dbx[6], dby[6], dbz[6] = -2 * C2[2] * x, -2 * C2[2] * y, 4 * C2[2] * z
        dbx[7], dbz[7] = C2[3] * z, C2[3] * x
        dbx[8], dby[8] = 2 * C2[4] * x, -2 * C2[4] * y
    if degree >= 3:
        dbx[9], dby[9] = 6 * C3[0] * xy, C3[0] * (3 * xx - 3 * yy)
        dbx[10], dby[10], dbz[10] = C3[1] * yz, C3[1] * xz, C3[1] * xy
        dbx[11], dby[11], dbz[11] = -2 * C3[2] * xy, C3[2] * (4 * zz - xx - 3 * yy), 8 * C3[2] * yz
        dbx[12], dby[12], dbz[12] = -6 * C3[3] * xz, -6 * C3[3] * yz, C3[3] * (6 * zz - 3 * xx - 3 * yy)
        dbx[13], dby[13], dbz[13] = C3[4] * (4 * zz - 3 * xx - yy), -2 * C3[4] * xy, 8 * C3[4] * xz
        dbx[14], dby[14], dbz[14] = 2 * C3[5] * xz, -2 * C3[5] * yz, C3[5] * (xx - yy)
        dbx[15], dby[15] = C3[6] * (3 * xx - 3 * yy), -6 * C3[6] * xy
    for c in range(3):
        v = 0.5
        for k in range(nb):
            v += basis[k] * sh[g, k, c]
        gc[c] = gcol[c] if v >= 0.0 else 0.0  # clamp_min(0) passes where v >= 0
    gx = gy = gz = 0.0
    for k in range(nb):
        wk = 0.0
        for c in range(3):
            g_sh[g, k, c] = basis[k] * gc[c]
            wk += sh[g, k, c] * gc[c]
        gx += dbx[k] * wk
        gy += dby[k] * wk
        gz += dbz[k] * wk
    if nrm > 1e-12:
        dot = x * gx + y * gy + z * gz
        g_mu[0] += (gx - x * dot) / nrm
        g_mu[1] += (gy - y * dot) / nrm
        g_mu[2] += (gz - z * dot) / nrm


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _params_vjp(g, means, quats, scales, w2c, g_rg, g_s, g_mc, g_mu, g_means, g_quats, g_scales, G):
    """The shared tail: (g_mc, g_Rg, g_s) of Gaussian g to its mean, quaternion and scales
    (G (3, 3): scratch)."""
    for j in range(3):
        g_means[g, j] = w2c[0, j] * g_mc[0] + w2c[1, j] * g_mc[1] + w2c[2, j] * g_mc[2] + g_mu[j]
        sc = scales[g, j]
        if abs(sc) >= MIN_SCALE:
            g_scales[g, j] = g_s[j] * (1.0 if sc > 0.0 else -1.0)
    qw, qx, qy, qz = quats[g, 0], quats[g, 1], quats[g, 2], quats[g, 3]
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not (n > 1e-12):
        return
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    # g_Rq = R_c^T g_Rg
    for i in range(3):
        for j in range(3):
            G[i, j] = w2c[0, i] * g_rg[0, j] + w2c[1, i] * g_rg[1, j] + w2c[2, i] * g_rg[2, j]
    gw = 2 * (-z * G[0, 1] + y * G[0, 2] + z * G[1, 0] - x * G[1, 2] - y * G[2, 0] + x * G[2, 1])
    gx = 2 * (y * G[0, 1] + z * G[0, 2] + y * G[1, 0] - 2 * x * G[1, 1] - w * G[1, 2] + z * G[2, 0]
              + w * G[2, 1] - 2 * x * G[2, 2])
    gy = 2 * (-2 * y * G[0, 0] + x * G[0, 1] + w * G[0, 2] + x * G[1, 0] + z * G[1, 2] - w * G[2, 0]
              + z * G[2, 1] - 2 * y * G[2, 2])
    gz = 2 * (-2 * z * G[0, 0] - w * G[0, 1] + x * G[0, 2] + w * G[1, 0] - 2 * z * G[1, 1] + y * G[1, 2]
              + x * G[2, 0] + y * G[2, 1])
    dot = w * gw + x * gx + y * gy + z * gz
    g_quats[g, 0] = (gw - w * dot) / n
    g_quats[g, 1] = (gx - x * dot) / n
    g_quats[g, 2] = (gy - y * dot) / n
    g_quats[g, 3] = (gz - z * dot) / n


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _has_grad(red, g):
    for c in range(red.shape[1]):
        if red[g, c] != 0.0:
            return True
    return False


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # see INLINE
def _vjp_start(g, means, quats, scales, opacities, sh, degree, w2c, center, red, op_col, mc, rg, s, gcol,
               g_mu, g_opac, g_sh, scr):
    """The part both VJPs share: False for a row without upstream gradient or with a non-finite
    value; else mc, R_g, s filled, the opacity's gradient (red[g, op_col], passed where the input is
    in [0, 1]), the SH coefficients' (colour gradient red[g, op_col + 1: op_col + 4]) and the colour
    direction's part of the mean's gradient in g_mu."""
    if not _has_grad(red, g) or not _finite_row(g, means, quats, scales, opacities, sh):
        return False
    _gaussian_camera(g, means, quats, scales, w2c, mc, rg, s)
    if 0.0 <= opacities[g] <= 1.0:
        g_opac[g] = red[g, op_col]
    for c in range(3):
        gcol[c] = red[g, op_col + 1 + c]
        g_mu[c] = 0.0
    _colour_vjp(g, means, sh, degree, center, gcol, g_sh, g_mu, scr)
    return True


def vjp_v(means, quats, scales, opacities, sh, degree, w2c, red):
    """Gradients (means, quats, scales, opacities, sh; the inputs' dtypes, computed in float64) of
    the V rows' upstream gradients ``red`` (N, 16): whitening M (9, row-major), m0 (3), opacity,
    colour (3)."""
    grads = _grad_buffers(means, quats, scales, opacities, sh)
    _vjp_v_into(means, quats, scales, opacities, sh, degree, w2c, red, *grads)
    return grads


@njit(cache=True, parallel=True, error_model="numpy")
def _vjp_v_into(means, quats, scales, opacities, sh, degree, w2c, red, g_means, g_quats, g_scales, g_opac,
                g_sh):
    """:func:`vjp_v` into the caller's zeroed gradients."""
    n = means.shape[0]
    center = _centre(w2c)
    nb, step = _blocks(n)
    for blk in prange(nb):
        mc, rg, s = np.empty(3), np.empty((3, 3)), np.empty(3)
        g_rg, g_s, g_mc, g_mu, gcol = np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        scr, gq = np.empty((5, 16)), np.empty((3, 3))
        for g in range(blk * step, min(n, (blk + 1) * step)):
            if not _vjp_start(g, means, quats, scales, opacities, sh, degree, w2c, center, red, 12, mc, rg, s,
                              gcol, g_mu, g_opac, g_sh, scr):
                continue
            for c in range(3):
                g_mc[c] = 0.0
            for r in range(3):
                acc = 0.0
                for c in range(3):
                    mrc = rg[c, r] / s[r]
                    gm = red[g, 3 * r + c] + red[g, 9 + r] * mc[c]
                    g_mc[c] += mrc * red[g, 9 + r]
                    g_rg[c, r] = gm / s[r]
                    acc += gm * mrc
                g_s[r] = -acc / s[r]
            _params_vjp(g, means, quats, scales, w2c, g_rg, g_s, g_mc, g_mu, g_means, g_quats, g_scales, gq)
    return g_means, g_quats, g_scales, g_opac, g_sh


def vjp_r(means, quats, scales, opacities, sh, degree, w2c, kmat, width, height, red):
    """Gradients (means, quats, scales, opacities, sh; the inputs' dtypes, computed in float64) of
    the R rows' upstream gradients ``red`` (N, 10): means2d (2), conic (xx, xy, yy), opacity,
    colour (3), camera z."""
    grads = _grad_buffers(means, quats, scales, opacities, sh)
    _vjp_r_into(means, quats, scales, opacities, sh, degree, w2c, kmat, width, height, red, *grads)
    return grads


@njit(cache=True, parallel=True, error_model="numpy")
def _vjp_r_into(means, quats, scales, opacities, sh, degree, w2c, kmat, width, height, red, g_means, g_quats,
                g_scales, g_opac, g_sh):
    """:func:`vjp_r` into the caller's zeroed gradients."""
    n = means.shape[0]
    center = _centre(w2c)
    fx, fy = kmat[0, 0], kmat[1, 1]
    lim = _uv_limits(kmat, width, height)
    u_lo, u_hi, v_lo, v_hi = lim
    nb, step = _blocks(n)
    for blk in prange(nb):
        mc, rg, s, cov = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3))
        g_rg, g_s, g_mc, g_mu, gcol = np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        scr, gq = np.empty((5, 16)), np.empty((3, 3))
        gsig, j0, j1, sj0, sj1 = np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        for g in range(blk * step, min(n, (blk + 1) * step)):
            if not _vjp_start(g, means, quats, scales, opacities, sh, degree, w2c, center, red, 5, mc, rg, s,
                              gcol, g_mu, g_opac, g_sh, scr):
                continue
            _covariance(rg, s, cov)
            zc, u, v, a, b, c = _ewa(mc, cov, fx, fy, lim, j0, j1, sj0, sj1)
            ur, vr = mc[0] / zc, mc[1] / zc  # unclamped: the clamps pass no gradient
            det_raw = a * c - b * b
            det = max(det_raw, 1e-12)
            gc0, gc1, gc2 = red[g, 2], red[g, 3], red[g, 4]
            g_det = -(gc0 * c - gc1 * b + gc2 * a) / (det * det) if det_raw >= 1e-12 else 0.0
            g_a = gc2 / det + g_det * c
            g_b = -gc1 / det - 2.0 * b * g_det
            g_c = gc0 / det + g_det * a
            for i in range(3):
                for k in range(3):
                    gsig[i, k] = g_a * j0[i] * j0[k] + g_b * j0[i] * j1[k] + g_c * j1[i] * j1[k]
            # Sigma = A A^T, A = R_g diag(s): g_A = (g_Sigma + g_Sigma^T) A
            for i in range(3):
                for k in range(3):
                    ga = 0.0
                    for m in range(3):
                        ga += (gsig[i, m] + gsig[m, i]) * rg[m, k] * s[k]
                    g_rg[i, k] = ga * s[k]
            for k in range(3):
                acc = 0.0
                for i in range(3):
                    acc += g_rg[i, k] * rg[i, k]
                g_s[k] = acc / s[k]
            gj00 = 2.0 * g_a * sj0[0] + g_b * sj1[0]
            gj02 = 2.0 * g_a * sj0[2] + g_b * sj1[2]
            gj11 = g_b * sj0[1] + 2.0 * g_c * sj1[1]
            gj12 = g_b * sj0[2] + 2.0 * g_c * sj1[2]
            z2 = zc * zc
            gz = -fx / z2 * gj00 + fx * u / z2 * gj02 - fy / z2 * gj11 + fy * v / z2 * gj12
            gu, gv = -fx / zc * gj02, -fy / zc * gj12
            gx = gy = 0.0
            if u_lo < ur < u_hi:
                gx += gu / zc
                gz -= gu * mc[0] / z2
            if v_lo < vr < v_hi:
                gy += gv / zc
                gz -= gv * mc[1] / z2
            gx += fx / zc * red[g, 0]
            gz -= fx * mc[0] / z2 * red[g, 0]
            gy += fy / zc * red[g, 1]
            gz -= fy * mc[1] / z2 * red[g, 1]
            g_mc[0], g_mc[1] = gx, gy
            g_mc[2] = (gz if mc[2] >= 1e-6 else 0.0) + red[g, 9]
            _params_vjp(g, means, quats, scales, w2c, g_rg, g_s, g_mc, g_mu, g_means, g_quats, g_scales, gq)
    return g_means, g_quats, g_scales, g_opac, g_sh
