"""Starts for optimisation from scratch, 3DGS's way: Gaussians on points, or in a box.

:func:`gaussians_from_points` is 3D Gaussian Splatting's initialisation of a COLMAP point cloud:
one isotropic Gaussian per point, its standard deviation the root mean square distance to the
point's 3 nearest neighbours, opacity 0.1, identity rotation, the point's colour as the SH DC
band (``(c - 0.5) / C0``) and the higher bands zero. :func:`random_points` draws points uniformly
in a box with random colours (3DGS's "random" start of its synthetic scenes).
"""

from __future__ import annotations

import torch
from torch import Tensor

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.sh import rgb_to_sh
from voxeltto.render import render

__all__ = ["gaussians_from_points", "knn_rms_distance", "random_points", "recolor_from_views"]


def knn_rms_distance(points: Tensor, k: int = 3, chunk: int = 2048) -> Tensor:
    """(N,) root mean square distance of each point to its ``k`` nearest other points (brute force
    in chunks of ``chunk`` rows; float64)."""
    x = points.double()
    n = len(x)
    if n < 2:
        return torch.ones(n, dtype=torch.float64)
    k = min(k, n - 1)
    out = torch.empty(n, dtype=torch.float64)
    for a in range(0, n, chunk):
        d2 = torch.cdist(x[a:a + chunk], x).square()
        d2[torch.arange(len(d2)), torch.arange(a, a + len(d2))] = float("inf")  # not itself
        out[a:a + chunk] = d2.topk(k, dim=1, largest=False).values.mean(1).sqrt()
    return out


def gaussians_from_points(points: Tensor, colors: Tensor, sh_degree: int = 2,
                          opacity: float = 0.1) -> Gaussians:
    """One Gaussian per point (module doc); points (N, 3), colors (N, 3) in [0, 1]."""
    if points.dim() != 2 or points.shape[1] != 3 or colors.shape != points.shape:
        raise ValueError(f"points and colors must both be (N, 3), got {tuple(points.shape)} and "
                         f"{tuple(colors.shape)}")
    n = len(points)
    s = knn_rms_distance(points).clamp_min(1e-7).float()
    sh = torch.zeros(n, (sh_degree + 1) ** 2, 3)
    sh[:, 0] = rgb_to_sh(colors.float())
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    return Gaussians(points.float().clone(), quats, s[:, None].expand(n, 3).contiguous(),
                     torch.full((n,), float(opacity)), sh)


def random_points(n: int, lo: Tensor, hi: Tensor, seed: int = 0) -> tuple[Tensor, Tensor]:
    """``n`` points uniform in the box [lo, hi] and uniform random colours."""
    g = torch.Generator().manual_seed(int(seed))
    u = torch.rand(n, 3, generator=g)
    return lo.float() + u * (hi.float() - lo.float()), torch.rand(n, 3, generator=g)


@torch.no_grad()
def recolor_from_views(g: Gaussians, images: Tensor, cameras: Cameras, *, mode: str = "R",
                       tolerance: float = 0.1) -> tuple[Gaussians, Tensor]:
    """``g`` with each Gaussian's colour re-estimated from the views that see it: the mean of the
    image colours at its centre's pixel over the views where the centre lies on the rendered surface
    (camera z within ``tolerance`` of the scene's own rendered depth there: not occluded); the DC
    band set to that colour and the higher bands zeroed (a view-independent start). Gaussians that
    no view sees keep their SH. Returns (Gaussians, (N,) views that saw each)."""

    n = len(g)
    acc = torch.zeros(n, 3, dtype=torch.float64)
    cnt = torch.zeros(n, dtype=torch.float64)
    W, H = cameras.width, cameras.height
    for i in range(len(cameras)):
        out = render(g, cameras[i], mode=mode)
        depth = out.depth[0] if out.valid is None else torch.where(out.valid[0], out.depth[0], 0.0)
        w2c, K = cameras.w2c[i].to(g.means), cameras.K[i].to(g.means)
        p = g.means @ w2c[:3, :3].T + w2c[:3, 3]
        z = p[:, 2]
        zs = z.clamp_min(1e-6)
        u = (K[0, 0] * p[:, 0] / zs + K[0, 2]).floor().long()
        v = (K[1, 1] * p[:, 1] / zs + K[1, 2]).floor().long()
        inside = (z > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        uc, vc = u.clamp(0, W - 1), v.clamp(0, H - 1)
        d = depth[vc, uc]
        ok = inside & (d > 0) & ((z - d).abs() <= tolerance * d)
        col = images[i][:, vc, uc].T.double()  # (N, 3)
        acc += torch.where(ok[:, None], col, 0.0)
        cnt += ok.double()
    seen = cnt > 0
    sh = g.sh.clone()
    rgb = (acc / cnt.clamp_min(1)[:, None]).to(sh.dtype)
    sh[seen, 0] = rgb_to_sh(rgb[seen])
    sh[seen, 1:] = 0.0
    return Gaussians(g.means, g.quats, g.scales, g.opacities, sh), cnt
