"""The 3D Gaussian scene type.

Conventions: means in world units; quaternions (w, x, y, z), normalised on use; scales are
linear standard deviations along the rotated axes (Sigma = R diag(s^2) R^T); opacities activated
in [0, 1]; SH coefficients (N, (deg+1)^2, 3) in the 3DGS convention (see :mod:`voxeltto.core.sh`).
File formats with logit opacities / log scales convert at the edges (``voxeltto.io``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from .geometry import check_finite, check_shape, normalize_quat, quat_to_rotmat
from .sh import eval_sh, sh_degree_of

__all__ = ["Gaussians", "covariance_from_scale_rot"]


def covariance_from_scale_rot(quats: Tensor, scales: Tensor) -> Tensor:
    """Sigma = R diag(s^2) R^T. quats (N, 4) wxyz, scales (N, 3) -> (N, 3, 3)."""
    R = quat_to_rotmat(normalize_quat(quats), validate=False)
    M = R * scales[..., None, :]
    return M @ M.transpose(-1, -2)


@dataclass
class Gaussians:
    """N Gaussians. means (N, 3); quats (N, 4) wxyz; scales (N, 3) linear; opacities (N,);
    sh (N, (d+1)^2, 3) with d in 0..3."""

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    sh: Tensor

    def __post_init__(self) -> None:
        check_shape("means", self.means, None, 3)
        check_shape("quats", self.quats, None, 4)
        check_shape("scales", self.scales, None, 3)
        check_shape("sh", self.sh, None, None, 3)
        n = self.means.shape[0]
        for name in ("quats", "scales", "opacities", "sh"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} rows, means has {n}")
        if self.opacities.dim() != 1:
            raise ValueError(f"opacities must have shape (N,), got {tuple(self.opacities.shape)}")
        sh_degree_of(self.sh.shape[1])

    def validate(self) -> Gaussians:
        """Strict checks for user-supplied scenes (finite values, unit-able quaternions, ranges)."""
        for f in fields(self):
            check_finite(f.name, getattr(self, f.name))
        if bool((self.quats.norm(dim=-1) < 1e-8).any()):
            raise ValueError("degenerate quaternion(s): zero norm")
        if bool((self.scales < 0).any()):
            raise ValueError("scales must be non-negative (linear standard deviations)")
        if bool((self.opacities < 0).any()) or bool((self.opacities > 1).any()):
            raise ValueError("opacities must be activated values in [0, 1]")
        return self

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.sh.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    def rotations(self) -> Tensor:
        """(N, 3, 3) rotation matrices of the normalised quaternions."""
        return quat_to_rotmat(normalize_quat(self.quats), validate=False)

    def covariances(self) -> Tensor:
        """(N, 3, 3) world-space covariances."""
        return covariance_from_scale_rot(self.quats, self.scales)

    def colors(self, camera_center: Tensor, degree: int | None = None) -> Tensor:
        """(N, 3) colours seen from ``camera_center`` (3,) (direction to each mean)."""
        d = self.means - camera_center
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return eval_sh(self.sh, d, degree)

    def select(self, idx: Tensor) -> Gaussians:
        """Subset by boolean mask or integer index."""
        return Gaussians(*(getattr(self, f.name)[idx] for f in fields(self)))

    def to(self, device=None, dtype=None) -> Gaussians:
        return Gaussians(*(getattr(self, f.name).to(device=device, dtype=dtype) for f in fields(self)))

    def detach(self) -> Gaussians:
        return Gaussians(*(getattr(self, f.name).detach() for f in fields(self)))

    @staticmethod
    def cat(parts: list[Gaussians]) -> Gaussians:
        """Concatenate; lower SH degrees are zero-padded to the highest one."""
        if not parts:
            raise ValueError("cannot concatenate an empty list of Gaussians")
        k = max(p.sh.shape[1] for p in parts)
        shs = [torch.nn.functional.pad(p.sh, (0, 0, 0, k - p.sh.shape[1])) for p in parts]
        return Gaussians(
            torch.cat([p.means for p in parts]),
            torch.cat([p.quats for p in parts]),
            torch.cat([p.scales for p in parts]),
            torch.cat([p.opacities for p in parts]),
            torch.cat(shs),
        )
