"""Per-view preparation of Gaussians: sanitising, culling, camera space, colours, EWA projection.

Everything here is per Gaussian (no pixels), plain differentiable torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..core.geometry import normalize_quat, quat_to_rotmat
from ..core.sh import eval_sh

__all__ = ["ViewGaussians", "prepare_view", "ewa_project", "ALPHA_MIN", "ALPHA_MAX", "T_MIN", "EPS2D"]

ALPHA_MIN = 1.0 / 255.0  # a Gaussian below this alpha at a pixel is skipped there
ALPHA_MAX = 0.99  # alpha clamp; keeps 1 - alpha >= 0.01 so every log/ratio below is finite
T_MIN = 1e-4  # front-to-back compositing stops before the transmittance would drop below this
EPS2D = 0.3  # R mode: pixel^2 dilation of the 2D covariance (3DGS / gsplat classic)


@dataclass
class ViewGaussians:
    """The Gaussians as one camera sees them (all (N, ...) with N the full count).

    keep: (N,) bool, near < z < far, finite inputs, opacity able to reach ALPHA_MIN;
    mean_c: (N, 3) camera-space means; cov_c: (N, 3, 3) camera-space covariances;
    whiten: (N, 3, 3) M with M^T M = cov_c^-1 (M = S^-1 R_q^T R_cam^T); m0: (N, 3) M mean_c;
    opacity: (N,); color: (N, 3) SH evaluated towards the mean.
    """

    keep: Tensor
    mean_c: Tensor
    cov_c: Tensor
    whiten: Tensor
    m0: Tensor
    opacity: Tensor
    color: Tensor


def _finite_rows(x: Tensor) -> Tensor:
    return torch.isfinite(x.flatten(1) if x.dim() > 1 else x[:, None]).all(dim=1)


def _safe(x: Tensor, ok: Tensor, fill: float = 0.0) -> Tensor:
    """Replace rows that are not ``ok`` by ``fill`` (a select, so no NaN reaches the gradients)."""
    shape = (-1,) + (1,) * (x.dim() - 1)
    return torch.where(ok.reshape(shape), x, torch.full_like(x, fill))


def prepare_view(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
                 w2c: Tensor, *, near: float, far: float, sh_degree: int | None,
                 min_scale: float = 1e-6) -> ViewGaussians:
    """Camera-space quantities of all Gaussians for one view.

    means (N, 3), quats (N, 4) wxyz, scales (N, 3) linear, opacities (N,), sh (N, K, 3);
    w2c (4, 4). Non-finite rows, zero quaternions (identity) and zero scales (clamped at
    ``min_scale``) never produce NaNs; non-finite rows are culled.
    """
    finite = (_finite_rows(means) & _finite_rows(quats) & _finite_rows(scales) & torch.isfinite(opacities)
              & _finite_rows(sh))
    means = _safe(means, finite)
    quats = _safe(quats, finite)
    scales = _safe(scales, finite, 1.0).abs().clamp_min(min_scale)
    opacities = _safe(opacities, finite).clamp(0.0, 1.0)
    sh = _safe(sh, finite)

    Rc = w2c[:3, :3]
    tc = w2c[:3, 3]
    mean_c = means @ Rc.T + tc
    Rq = quat_to_rotmat(normalize_quat(quats), validate=False)
    Rg = Rc @ Rq  # (N, 3, 3) Gaussian axes in camera space
    RS = Rg * scales[:, None, :]
    cov_c = RS @ RS.transpose(-1, -2)
    whiten = Rg.transpose(-1, -2) / scales[:, :, None]
    m0 = (whiten @ mean_c[:, :, None])[..., 0]

    z = mean_c[:, 2]
    keep = finite & (z > near) & (z < far) & (opacities * 255.0 >= 1.0)
    center = -(Rc.T @ tc)
    d = means - center
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    color = eval_sh(sh, d, sh_degree)
    return ViewGaussians(keep, mean_c, cov_c, whiten, m0, opacities, color)


def ewa_project(mean_c: Tensor, cov_c: Tensor, K: Tensor, width: int, height: int,
                eps2d: float = EPS2D) -> tuple[Tensor, Tensor, Tensor]:
    """gsplat-classic EWA projection (Jacobian at the mean, clamped as gsplat does).

    mean_c (N, 3) with z > 0, cov_c (N, 3, 3), K (3, 3) -> means2d (N, 2) pixels, cov2d (N, 2, 2)
    dilated by ``eps2d`` px^2, conic (N, 3) = (xx, xy, yy) of its inverse.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y = mean_c[:, 0], mean_c[:, 1]
    z = mean_c[:, 2].clamp_min(1e-6)
    tan_x = 0.5 * width / fx
    tan_y = 0.5 * height / fy
    # The clamp limits the Jacobian of far off-screen Gaussians (asymmetric if cx is off-centre).
    u = torch.minimum(torch.maximum(x / z, -(cx / fx + 0.3 * tan_x)), (width - cx) / fx + 0.3 * tan_x)
    v = torch.minimum(torch.maximum(y / z, -(cy / fy + 0.3 * tan_y)), (height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(z)
    J = torch.stack([
        torch.stack([fx / z, zero, -fx * u / z], -1),
        torch.stack([zero, fy / z, -fy * v / z], -1),
    ], dim=-2)  # (N, 2, 3)
    cov2d = J @ cov_c @ J.transpose(-1, -2)
    cov2d = cov2d + eps2d * torch.eye(2, dtype=cov2d.dtype, device=cov2d.device)
    a, b, c = cov2d[:, 0, 0], cov2d[:, 0, 1], cov2d[:, 1, 1]
    det = (a * c - b * b).clamp_min(1e-12)
    conic = torch.stack([c / det, -b / det, a / det], dim=-1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)
    return means2d, cov2d, conic
