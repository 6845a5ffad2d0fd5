"""The packed per-Gaussian rows the projection stage (:mod:`..cpu_project`) writes and the pixel
kernels read: one float64 row per Gaussian and view, its columns named here (numba reads these
module-level ints as compile-time constants, so a named column costs what a literal does).

V (stochastic solid): the whitening matrix M = S^-1 R^T (row-major), m0 = M mu (mu the mean in
camera space), the clamped opacity, the keep level 2 log(o / ALPHA_MIN) (a pair is kept when
q* <= level), the view-dependent colour.
R (3DGS): the projected mean (pixels), the inverse 2D covariance (the EWA conic), the clamped
opacity, log(ALPHA_MIN / o) (a pixel is reached when power >= it), the colour, camera z.
"""

from __future__ import annotations

__all__ = [
    "R_COLS", "R_CXX", "R_CXY", "R_CYY", "R_LOG_LEVEL", "R_MX", "R_MY", "R_OPACITY", "R_RGB", "R_Z",
    "V_COLS", "V_LEVEL", "V_M", "V_M0", "V_OPACITY", "V_RGB",
]

# V rows
V_M = 0  # 0-8: M row-major (M[r, c] at V_M + 3 r + c)
V_M0 = 9  # 9-11: m0 = M mu
V_OPACITY = 12
V_LEVEL = 13
V_RGB = 14  # 14-16
V_COLS = 17

# R rows
R_MX = 0  # projected mean, pixels
R_MY = 1
R_CXX = 2  # conic (inverse 2D covariance): xx, xy, yy
R_CXY = 3
R_CYY = 4
R_OPACITY = 5
R_LOG_LEVEL = 6
R_RGB = 7  # 7-9
R_Z = 10  # camera z of the mean
R_COLS = 11
