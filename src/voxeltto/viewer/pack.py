"""Pack Gaussians into the compact buffer the browser viewer draws.

The page needs, per splat, the mean, the world covariance (6 unique entries) and an RGBA colour.
Colour is the view-independent SH DC term (3DGS convention: 0.5 + SH_C0 * dc, clamped); the
higher bands are dropped because the viewer sorts and blends on the CPU-side order only.

Layout: little-endian float32 rows of 13 values
``[x, y, z, c_xx, c_xy, c_xz, c_yy, c_yz, c_zz, r, g, b, a]``.
"""

from __future__ import annotations

import numpy as np
import torch

from voxeltto.core import Gaussians
from voxeltto.core.sh import SH_C0

__all__ = ["FLOATS_PER_SPLAT", "pack_gaussians", "unpack_splats"]

FLOATS_PER_SPLAT = 13


def pack_gaussians(g: Gaussians, *, min_opacity: float = 1.0 / 255.0) -> bytes:
    """Gaussians -> bytes of (M, 13) float32 rows; splats fainter than ``min_opacity`` are dropped."""
    g = g.detach().to("cpu", torch.float64)
    keep = g.opacities >= min_opacity
    g = g.select(keep)
    cov = g.covariances()
    iu = torch.tensor([0, 0, 0, 1, 1, 2]), torch.tensor([0, 1, 2, 1, 2, 2])
    rgb = (0.5 + SH_C0 * g.sh[:, 0, :]).clamp(0.0, 1.0)
    rows = torch.cat([g.means, cov[:, iu[0], iu[1]], rgb, g.opacities[:, None]], dim=1)
    return rows.to(torch.float32).numpy().astype("<f4").tobytes()


def unpack_splats(data: bytes) -> np.ndarray:
    """bytes -> (M, 13) float32 array (the inverse of :func:`pack_gaussians`' row layout)."""
    if len(data) % (4 * FLOATS_PER_SPLAT):
        raise ValueError(f"splat buffer of {len(data)} bytes is not a whole number of 52-byte rows")
    return np.frombuffer(data, dtype="<f4").reshape(-1, FLOATS_PER_SPLAT)
