"""The optimised parameters: Gaussians as unconstrained tensors, cameras as small corrections.

Gaussians (3DGS's parametrisation): ``means`` (N, 3); ``log_scales`` (N, 3); ``quats`` (N, 4),
normalised by the renderer; ``logit_opacities`` (N,); ``sh0`` (N, 1, 3), the DC band, and
``shN`` (N, K - 1, 3), the higher bands (their own learning rate). :func:`to_params` and
:func:`to_gaussians` convert both ways; opacities are clamped to [1e-4, 1 - 1e-4] and scales to
>= 1e-9 on the way in, so that the logs and logits stay finite.

Cameras (gsplat's ``pose_opt``): view i is rendered with

    w2c_i' = [R_i | p_i - R_i p_i + e * t_i] @ w2c_i,   R_i = exp([w_i]x),
    fx_i' = fx_i exp(f_i),  fy_i' = fy_i exp(f_i)

with w_i a rotation vector (radians), t_i a translation in units of the scene extent e and f_i
a log focal factor, all starting at 0 (the given camera); the principal point stays. The rotation
turns about p_i = (0, 0, z_i), the point on the optical axis at the median depth z_i of the
scene in view i, not about the camera centre: turning about the centre by a small angle moves
the image of a scene at depth z much as a sideways step of z times the angle does, a long
valley of the loss that Adam crawls along; about p_i the two are nearly independent (the
rotation changes the perspective, the translation shifts the image). View 0's pose stays
fixed: it holds the frame, the Gaussians move with it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from voxeltto.core import Cameras, Gaussians

__all__ = ["CameraCorrection", "GROUPS", "rotvec_to_rotmat", "to_gaussians", "to_params"]

GROUPS = ("means", "log_scales", "quats", "logit_opacities", "sh0", "shN")


def to_params(g: Gaussians) -> dict[str, Tensor]:
    """Leaf tensors (float32 copies, requires_grad) of ``g`` by :data:`GROUPS`."""
    o = g.opacities.detach().float().clamp(1e-4, 1 - 1e-4)
    out = {
        "means": g.means.detach().float(),
        "log_scales": g.scales.detach().float().clamp_min(1e-9).log(),
        "quats": g.quats.detach().float(),
        "logit_opacities": torch.log(o) - torch.log1p(-o),
        "sh0": g.sh.detach().float()[:, :1],
        "shN": g.sh.detach().float()[:, 1:],
    }
    return {k: v.clone().contiguous().requires_grad_(True) for k, v in out.items()}


def to_gaussians(p: dict[str, Tensor]) -> Gaussians:
    """The Gaussians that ``p`` parametrises (differentiable in ``p``)."""
    return Gaussians(p["means"], p["quats"], p["log_scales"].exp(), torch.sigmoid(p["logit_opacities"]),
                     torch.cat([p["sh0"], p["shN"]], dim=1))


def rotvec_to_rotmat(w: Tensor) -> Tensor:
    """Rodrigues' formula, (..., 3) rotation vectors -> (..., 3, 3), smooth through w = 0 (the
    series of sin(a)/a and (1 - cos a)/a^2 below 1e-4 rad)."""
    a2 = (w * w).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    a = a2.clamp_min(1e-24).sqrt()
    small = a2 < 1e-8
    s = torch.where(small, 1 - a2 / 6, torch.sin(a) / a)
    c = torch.where(small, 0.5 - a2 / 24, (1 - torch.cos(a)) / a2.clamp_min(1e-24))
    zero = torch.zeros_like(w[..., 0])
    K = torch.stack([zero, -w[..., 2], w[..., 1], w[..., 2], zero, -w[..., 0], -w[..., 1], w[..., 0], zero],
                    dim=-1).reshape(*w.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + s * K + c * (K @ K)


class CameraCorrection:
    """Per-view pose and focal corrections of ``cameras`` (module doc); ``extent`` scales the
    translations. ``params()`` are the leaf tensors to optimise."""

    def __init__(self, cameras: Cameras, extent: float, pivots: Tensor | None = None):
        n = len(cameras)
        self.base = cameras.to(dtype=torch.float32)
        self.extent = float(extent)
        dev = self.base.w2c.device
        self.rot = torch.zeros(n, 3, device=dev, requires_grad=True)
        self.trans = torch.zeros(n, 3, device=dev, requires_grad=True)
        self.log_f = torch.zeros(n, device=dev, requires_grad=True)
        self.pivots = torch.zeros(n, device=dev) if pivots is None else pivots.detach().float().to(dev)

    @staticmethod
    def median_depths(cameras: Cameras, means: Tensor) -> Tensor:
        """(N,) the median camera z of the ``means`` in front of each camera (the pivots)."""
        out = []
        for i in range(len(cameras)):
            w2c = cameras.w2c[i].to(means)
            z = means @ w2c[2, :3] + w2c[2, 3]
            z = z[z > 0]
            out.append(z.median() if len(z) else z.new_tensor(1.0))
        return torch.stack(out)

    def params(self) -> list[Tensor]:
        return [self.rot, self.trans, self.log_f]

    def camera(self, i: int) -> Cameras:
        """View ``i``'s corrected camera (differentiable in the corrections)."""
        c = self.base[i]
        if i == 0:
            w2c = c.w2c
        else:
            D = torch.eye(4, dtype=torch.float32, device=c.w2c.device)
            R = rotvec_to_rotmat(self.rot[i])
            p = torch.zeros(3, device=R.device, dtype=R.dtype)
            p = torch.cat([p[:2], self.pivots[i:i + 1]])
            t = p - R @ p + self.extent * self.trans[i]
            D = torch.cat([torch.cat([R, t[:, None]], 1), D[3:]], 0)
            w2c = D[None] @ c.w2c
        f = torch.exp(self.log_f[i])
        one = torch.ones_like(f)
        S = torch.stack([f, one, one, one, f, one, one, one, one]).reshape(3, 3)  # fx, fy only
        return Cameras(w2c, c.K * S, c.height, c.width)

    @torch.no_grad()
    def cameras(self) -> Cameras:
        """All views' corrected cameras (detached)."""
        parts = [self.camera(i) for i in range(len(self.base))]
        return Cameras(torch.cat([p.w2c for p in parts]), torch.cat([p.K for p in parts]),
                       self.base.height, self.base.width)
