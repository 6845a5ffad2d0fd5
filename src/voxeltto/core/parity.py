"""How closely a fast kernel must agree with its reference twin, and the small seeded inputs both
sides are compared on: one place for the tests and ``scripts/gpu_check.py`` (which holds the GPU
kernels to the same numbers).

* Triton R against the PyTorch reference: forward maps within :data:`TRITON_R`; gradients within
  :data:`TRITON_R_GRAD` of the largest reference gradient (plus 1e-6).
* Triton V (median depth): :data:`TRITON_V`, gradients :data:`TRITON_V_GRAD`.
* Sparse conv backends against each other and against dense conv3d: forward :data:`SPARSE_FWD`,
  gradients :data:`SPARSE_BWD`; a whole U-Net stack, whose gradients sum tens of thousands of
  terms in another order, max |d| / max |ref| <= :data:`UNET_REL`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .cameras import Cameras, intrinsics_matrix
from .gaussians import Gaussians
from .geometry import make_w2c, quat_to_rotmat

__all__ = ["SPARSE_BWD", "SPARSE_FWD", "TRITON_R", "TRITON_R_GRAD", "TRITON_V", "TRITON_V_GRAD", "Tol",
           "UNET_REL", "parity_camera", "parity_scene", "sparse_coords"]


@dataclass(frozen=True)
class Tol:
    """``torch.allclose(a, b, atol=atol, rtol=rtol)``."""

    atol: float
    rtol: float


TRITON_R = Tol(2e-5, 1e-4)
TRITON_R_GRAD = 1e-4
TRITON_V = Tol(1e-5, 1e-4)
TRITON_V_GRAD = 2e-3
SPARSE_FWD = Tol(1e-5, 1e-5)
SPARSE_BWD = Tol(1e-4, 1e-4)
UNET_REL = 1e-4


def parity_camera(n: int = 1, h: int = 20, w: int = 24, dtype=torch.float32, seed: int = 0) -> Cameras:
    """``n`` cameras near the identity (seeded), a fixed K, an h x w image."""
    g = torch.Generator().manual_seed(seed)
    K = intrinsics_matrix(*(torch.tensor(v) for v in (20.0, 22.0, 11.0, 10.5))).to(dtype)
    Rs, ts = [torch.eye(3, dtype=dtype)], [torch.zeros(3, dtype=dtype)]
    for _ in range(n - 1):
        Rs.append(quat_to_rotmat(torch.tensor([1.0, 0, 0, 0]) + 0.1 * torch.randn(4, generator=g)).to(dtype))
        ts.append((0.2 * torch.randn(3, generator=g)).to(dtype))
    return Cameras(make_w2c(torch.stack(Rs), torch.stack(ts)), K.expand(n, 3, 3).clone(), h, w)


def parity_scene(n: int = 40, seed: int = 0, dtype=torch.float32, spread: float = 1.5, zmin: float = 1.0,
                 zmax: float = 6.0) -> Gaussians:
    """``n`` random Gaussians (seeded) in front of :func:`parity_camera`'s first camera, SH degree 1."""
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([spread * torch.randn(n, generator=g), spread * torch.randn(n, generator=g),
                         zmin + (zmax - zmin) * torch.rand(n, generator=g)], -1)
    return Gaussians(means.to(dtype), torch.randn(n, 4, generator=g).to(dtype),
                     (0.05 + 0.4 * torch.rand(n, 3, generator=g)).to(dtype),
                     (0.05 + 0.9 * torch.rand(n, generator=g)).to(dtype),
                     (0.4 * torch.randn(n, 4, 3, generator=g)).to(dtype))


def sparse_coords(n: int = 300, extent: int = 9, seed: int = 0, batch: int = 1) -> Tensor:
    """Up to ``n`` distinct voxel coordinates (V, 4) ``[batch, x, y, z]`` in a cube of ``extent``,
    seeded and unsorted on purpose."""
    g = torch.Generator().manual_seed(seed)
    c = torch.randint(-extent // 2, extent - extent // 2, (n, 3), generator=g)
    b = torch.randint(0, batch, (n, 1), generator=g)
    c = torch.unique(torch.cat([b, c], 1), dim=0)
    return c[torch.randperm(len(c), generator=g)]
