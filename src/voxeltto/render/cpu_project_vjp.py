"""The backward of the per-Gaussian stage on the CPU (:mod:`.cpu_project` is its forward): the
vector-Jacobian products :func:`vjp_v` and :func:`vjp_r`.

Hand-derived, in float64, for the parameters (means, quats, scales, opacities, sh) with the
camera fixed; it is the derivative of :func:`.project.prepare_view` / :func:`.project.ewa_project`
with torch's conventions at the clamps (clamp, clamp_min: the gradient passes where the input is
inside the closed range; abs: sign, 0 at 0; minimum/maximum: the gradient goes to the argument
that is taken). Non-finite rows, culled rows and rows without an upstream gradient get zeros.

Shared chain, with mc = R_c mu + t, R_g = R_c R(q^), q^ = q / |q|, s = max(|scale|, MIN_SCALE):
  g_mu = R_c^T g_mc + (I - d d^T) g_d / |mu - c|   (d: unit direction of the SH colour)
  g_q = (g_q^ - q^ (q^ . g_q^)) / |q|,   g_q^ = dR(q^)/dq^ contracted with R_c^T g_Rg
  g_scale = g_s sign(scale) [|scale| >= MIN_SCALE]
V: M[r, c] = R_g[c, r] / s[r], m0 = M mc; with g_M' = g_M + g_m0 mc^T:
  g_mc = M^T g_m0,  g_Rg[c, r] = g_M'[r, c] / s[r],  g_s[r] = -sum_c g_M'[r, c] M[r, c] / s[r].
R (EWA): cov2d = J Sigma J^T + eps I (entries a, b, c), Sigma = A A^T with A = R_g diag(s):
  g_Sigma = g_a J0 J0^T + g_b J0 J1^T + g_c J1 J1^T,  g_A = (g_Sigma + g_Sigma^T) A,
  g_J0 = 2 g_a Sigma J0 + g_b Sigma J1,  g_J1 = g_b Sigma J0 + 2 g_c Sigma J1,
  then J's entries (fx/z, -fx u/z, fy/z, -fy v/z) and the means2d to (x, y, z).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..core.sh import SH_C1
from .cpu_project import (
    C2,
    C3,
    MIN_SCALE,
    _blocks,
    _centre,
    _covariance,
    _ewa,
    _finite_row,
    _gaussian_camera,
    _grad_buffers,
    _sh_basis,
    _uv_limits,
)

__all__ = ["vjp_r", "vjp_v"]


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
