"""Real spherical harmonics in the 3DGS convention (degrees 0-3).

colour = max(0, sum_k sh[k] * Y_k(d) + 0.5), d the unit direction from the camera centre to the
Gaussian mean. Coefficients are stored (N, (deg + 1)^2, 3): basis index first, then RGB.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["SH_C0", "sh_basis", "eval_sh", "rgb_to_sh", "sh_to_rgb", "num_sh_bases", "sh_degree_of"]

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def num_sh_bases(degree: int) -> int:
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    return (degree + 1) ** 2


def sh_degree_of(num_bases: int) -> int:
    for d in range(4):
        if (d + 1) ** 2 == num_bases:
            return d
    raise ValueError(f"{num_bases} SH coefficients per channel is not (d+1)^2 for d in 0..3")


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """Basis values Y_k(d) for unit directions (..., 3) -> (..., (degree+1)^2)."""
    out = [torch.full_like(dirs[..., 0], SH_C0)]
    if degree >= 1:
        x, y, z = dirs.unbind(-1)
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
        if degree >= 2:
            xx, yy, zz = x * x, y * y, z * z
            xy, yz, xz = x * y, y * z, x * z
            out += [SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz,
                    SH_C2[4] * (xx - yy)]
            if degree >= 3:
                out += [
                    SH_C3[0] * y * (3 * xx - yy),
                    SH_C3[1] * xy * z,
                    SH_C3[2] * y * (4 * zz - xx - yy),
                    SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
                    SH_C3[4] * x * (4 * zz - xx - yy),
                    SH_C3[5] * z * (xx - yy),
                    SH_C3[6] * x * (xx - 3 * yy),
                ]
    num_sh_bases(degree)
    return torch.stack(out, dim=-1)


def eval_sh(sh: Tensor, dirs: Tensor, degree: int | None = None) -> Tensor:
    """Colour from SH coefficients (..., K, 3) at unit directions (..., 3), 3DGS convention.

    ``degree`` may be lower than the stored one (only the first bands are used).
    """
    stored = sh_degree_of(sh.shape[-2])
    degree = stored if degree is None else degree
    if degree > stored:
        raise ValueError(f"asked for SH degree {degree} but only {stored} is stored")
    basis = sh_basis(dirs, degree)
    k = basis.shape[-1]
    rgb = (basis[..., :, None] * sh[..., :k, :]).sum(-2)
    return (rgb + 0.5).clamp_min(0.0)


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """DC coefficient that reproduces ``rgb`` (view independent)."""
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(dc: Tensor) -> Tensor:
    return dc * SH_C0 + 0.5
