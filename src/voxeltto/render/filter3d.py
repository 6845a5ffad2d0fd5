"""Mip-Splatting's 3D smoothing filter: every Gaussian at least as wide as the finest pixel that saw it.

A scene reconstructed from views of one resolution holds Gaussians about as wide as one pixel
footprint of those views. Looked at closer or at a higher resolution, they no longer overlap and
the surface shows a lattice of dots with gaps between them. Mip-Splatting (Yu et al. 2024, Sec. 4)
bounds each Gaussian's frequency by the finest sampling that constrained it: with ``z_n`` the
camera depth of the Gaussian's centre in input view n and ``f_n`` that view's focal length in
pixels, the highest sampling rate among the views whose image holds the centre is

    nu = max_n f_n / z_n                         (samples per world unit)

and the Gaussian is convolved with an isotropic Gaussian of variance ``s / nu^2`` (``s = 0.2``, the
paper's value: a little more than a box pixel's 1/12):

    Sigma'  = Sigma + (s / nu^2) I       i.e.  scale_i' = sqrt(scale_i^2 + s / nu^2)
    alpha'  = alpha sqrt(det Sigma / det Sigma') = alpha prod_i scale_i / scale_i'

(the opacity factor keeps the Gaussian's integral). That factor suits Gaussians optimised through
the filter, as Mip-Splatting's are; applied afterwards to a scene of flat surface Gaussians, as the
voxel decoder makes, it would thin each of them to near transparency (the thin axis grows most:
a Gaussian 0.01 footprints thick keeps ~2 % of its opacity) and open the very holes the filter is
there to close. ``keep_opacity=True`` (this project's default) therefore widens the Gaussians and
keeps their opacities: an opaque surface stays opaque. Adding an isotropic variance keeps the
rotation, so a filtered scene is an ordinary 3DGS scene that every viewer draws as it is
(:func:`fold`); :func:`unfold` takes the filter out again given the same variances. A Gaussian
that no view holds gets no filter (variance 0).
"""

from __future__ import annotations

import torch
from torch import Tensor

from voxeltto.core import Cameras, Gaussians

__all__ = ["FILTER_SCALE", "fold", "sampling_variance", "unfold"]

FILTER_SCALE = 0.2  # Mip-Splatting's s: the filter's variance in squared pixel footprints


def sampling_variance(means: Tensor, cameras: Cameras, *, s: float = FILTER_SCALE, near: float = 0.01,
                      chunk: int = 1 << 18) -> Tensor:
    """(N,) the filter variance ``s / nu^2`` of each mean (module doc; 0 where no view holds it),
    in the means' dtype."""
    x = means.detach()
    best = torch.zeros(len(x), dtype=torch.float64, device=x.device)  # nu: f / z, 0 = unseen
    W, H = cameras.width, cameras.height
    for i in range(len(cameras)):
        w2c = cameras.w2c[i].to(device=x.device, dtype=torch.float64)
        K = cameras.K[i].to(device=x.device, dtype=torch.float64)
        f = float(torch.maximum(K[0, 0], K[1, 1]))
        for a in range(0, len(x), chunk):
            p = x[a:a + chunk].double() @ w2c[:3, :3].T + w2c[:3, 3]
            z = p[:, 2]
            zs = z.clamp_min(near)
            u = K[0, 0] * p[:, 0] / zs + K[0, 2]
            v = K[1, 1] * p[:, 1] / zs + K[1, 2]
            seen = (z > near) & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
            rate = torch.where(seen, f / zs, 0.0)
            best[a:a + chunk] = torch.maximum(best[a:a + chunk], rate)
    var = torch.where(best > 0, s / best.clamp_min(1e-300) ** 2, 0.0)
    return var.to(means.dtype)


def fold(g: Gaussians, var: Tensor, *, keep_opacity: bool = True) -> Gaussians:
    """``g`` convolved with the isotropic filters of variance ``var`` (N,) (module doc);
    differentiable in ``g``. ``keep_opacity=False``: Mip-Splatting's integral-keeping opacity factor."""
    v = var.to(g.scales)[:, None]
    scales = torch.sqrt(g.scales * g.scales + v)
    if keep_opacity:
        return Gaussians(g.means, g.quats, scales, g.opacities, g.sh)
    coef = torch.prod(g.scales / scales.clamp_min(1e-30), dim=1)
    return Gaussians(g.means, g.quats, scales, g.opacities * coef, g.sh)


def unfold(g: Gaussians, var: Tensor, *, keep_opacity: bool = True) -> Gaussians:
    """The inverse of :func:`fold` for the same ``var`` and ``keep_opacity`` (scales clamped at 0
    where rounding would make them imaginary)."""
    v = var.to(g.scales)[:, None]
    scales = torch.sqrt((g.scales * g.scales - v).clamp_min(0.0))
    if keep_opacity:
        return Gaussians(g.means, g.quats, scales, g.opacities, g.sh)
    coef = torch.prod(scales / g.scales.clamp_min(1e-30), dim=1)
    return Gaussians(g.means, g.quats, scales, (g.opacities / coef.clamp_min(1e-30)).clamp(0.0, 1.0), g.sh)
