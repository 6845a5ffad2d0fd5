"""The depth scale that makes predicted depth agree with the *given* cameras across views.

After TTO the VFM's depth is mapped into the user's units by the scale of the trajectory
alignment (first camera + mean centre distance, :mod:`voxeltto.tto.align`). That scale comes
from the *predicted* camera translations, the least reliable part of the prediction, and a
wrong depth scale misplaces every lifted point once the depth is lifted with the given cameras.
The given cameras fix the scale themselves: lifted with the right factor ``k``, a pixel of view
``i`` lands in view ``j`` at the depth that view ``j`` predicts there; with a wrong factor the
fixed baselines put it elsewhere. :func:`fit_depth_scale` minimises that cross-view disagreement
over ``k`` (one dimension: a coarse log grid, then a fine one around the best value).

    k, info = fit_depth_scale(depth_user, given_cameras, init=1.0)
    depth_user = depth_user * k

The cost is a truncated mean over sampled pixels and view pairs of a depth term
``|log z_j(X_i(k)) - log(k D_j(pi_j(X_i(k))))|`` and/or a colour term ``|I_i(p) - I_j(pi_j(X_i(k)))|``
(bilinear); points that leave view ``j`` or fall behind it cost the truncation value, occluded
ones are capped by it. The colour term is the sharper one in practice: an imperfect depth map
blurs the depth term's optimum, while a wrong scale misregisters texture by whole pixels.
Without a baseline (all camera centres equal) the scale is unobservable and the initial value
is returned (``info["used"] = False``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from voxeltto.core.cameras import Cameras

__all__ = ["depth_consistency_cost", "fit_depth_scale"]


def _samples(depth: Tensor, conf: Tensor | None, n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Up to ``n`` valid pixel indices per view (the most confident half when conf is given).
    Returns (V, n) flat indices and a (V, n) validity mask."""
    V = depth.shape[0]
    flat = depth.reshape(V, -1)
    valid = torch.isfinite(flat) & (flat > 0)
    score = torch.rand(flat.shape, generator=gen, dtype=torch.float64).to(flat.device)
    if conf is not None:  # prefer confident pixels: rank by confidence, break ties randomly
        c = conf.reshape(V, -1).double()
        score = score + (c >= c.nanmedian(dim=1, keepdim=True).values).double()
    score = torch.where(valid, score, torch.full_like(score, -1.0))
    k = min(n, flat.shape[1])
    top = score.topk(k, dim=1)
    return top.indices, top.values >= 0


def depth_consistency_cost(depth: Tensor, cameras: Cameras, scales: Tensor, *, conf: Tensor | None = None,
                           images: Tensor | None = None, w_depth: float = 1.0, w_rgb: float = 1.0,
                           pixels: int = 2048, trunc: float = 0.2, trunc_rgb: float = 0.3,
                           seed: int = 0) -> Tensor:
    """Cross-view disagreement of ``scales[s] * depth`` under ``cameras``; lower is better.

    depth: (V, H, W) camera z (NaN / <= 0 = invalid); cameras: V cameras, same size as depth;
    scales: (S,) positive factors; conf: optional (V, H, W) confidence (samples prefer its upper
    half); images: optional (V, 3, H, W) in [0, 1] for the colour term. Returns (S,) float64:
    the mean over sampled pixels of view i (``pixels`` per view) and every other view j of
    ``w_depth * min(|log z - log(k D_j)|, trunc)`` (z: the lifted point's depth in j, D_j: view
    j's depth at its nearest pixel) plus ``w_rgb * min(|colour error|, trunc_rgb)`` rescaled to
    [0, trunc]; a point outside view j or behind it costs the cap of each term.
    """
    V, H, W = depth.shape
    if len(cameras) != V or (cameras.height, cameras.width) != (H, W):
        raise ValueError(f"need {V} cameras of {H}x{W} images, got {len(cameras)} of "
                         f"{cameras.height}x{cameras.width}")
    if V < 2:
        raise ValueError("the depth scale needs at least 2 views")
    scales = scales.to(torch.float64).reshape(-1)
    if not bool((scales > 0).all()):
        raise ValueError("scales must be positive")
    d = depth.detach().to(torch.float64)
    w2c = cameras.w2c.detach().to(torch.float64)
    K = cameras.K.detach().to(torch.float64)
    gen = torch.Generator().manual_seed(seed)
    idx, ok = _samples(d, None if conf is None else conf.detach(), pixels, gen)
    ys = (idx // W).to(torch.float64) + 0.5
    xs = (idx % W).to(torch.float64) + 0.5
    di = torch.gather(d.reshape(V, -1), 1, idx)  # (V, P)
    # camera-z rays of the sampled pixels, in the world frame: X(k) = C_i + k * d_i * ray
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1)  # (V, P, 3)
    rays_c = torch.einsum("vij,vpj->vpi", torch.linalg.inv(K), pix)
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    C = -torch.einsum("vji,vj->vi", R, t)  # centres
    rays_w = torch.einsum("vji,vpj->vpi", R, rays_c)  # R^T ray
    dflat = d.reshape(V, -1)
    total = torch.zeros(len(scales), dtype=torch.float64, device=d.device)
    count = 0
    if images is not None:
        img = images.detach().to(torch.float64)
        col_i = torch.gather(img.reshape(V, 3, -1), 2, idx[:, None].expand(-1, 3, -1))  # (V, 3, P)
    for i in range(V):
        X = C[i] + scales[:, None, None] * (di[i, :, None] * rays_w[i])[None]  # (S, P, 3)
        for j in range(V):
            if j == i:
                continue
            pc = torch.einsum("ab,spb->spa", R[j], X) + t[j]
            z = pc[..., 2]
            front = z > 1e-9
            zs = torch.where(front, z, torch.ones_like(z))
            u = K[j, 0, 0] * pc[..., 0] / zs + K[j, 0, 2]
            v = K[j, 1, 1] * pc[..., 1] / zs + K[j, 1, 2]
            inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            ui = u.clamp(0, W - 1).long()
            vi = v.clamp(0, H - 1).long()
            dj = dflat[j][vi * W + ui]
            good = inside & torch.isfinite(dj) & (dj > 0) & ok[i][None]
            dj = torch.where(good, dj, torch.ones_like(dj))
            r = (torch.log(zs) - torch.log(dj * scales[:, None])).abs()
            r = torch.where(good, r.clamp_max(trunc), torch.full_like(r, trunc))
            total += w_depth * (r * ok[i][None]).sum(1)
            if images is not None and w_rgb > 0:
                grid = torch.stack([u / W * 2 - 1, v / H * 2 - 1], -1)[None]  # (1, S, P, 2)
                cj = torch.nn.functional.grid_sample(img[j:j + 1], grid, mode="bilinear",
                                                     align_corners=False)[0]  # (3, S, P)
                e = (cj - col_i[i][:, None]).abs().mean(0)
                e = torch.where(inside, e.clamp_max(trunc_rgb), torch.full_like(e, trunc_rgb))
                e = e * (trunc / trunc_rgb)  # both terms on the same [0, trunc] range
                total += w_rgb * (e * ok[i][None]).sum(1)
            count += int(ok[i].sum())
    return total / max(count, 1)


def fit_depth_scale(depth: Tensor, cameras: Cameras, init: float = 1.0, *, span: float = 4.0,
                    conf: Tensor | None = None, images: Tensor | None = None, w_depth: float = 1.0,
                    w_rgb: float = 1.0, coarse: int = 49, fine: int = 25, pixels: int = 2048,
                    trunc: float = 0.2, seed: int = 0) -> tuple[float, dict]:
    """The factor ``k`` in ``[init / span, init * span]`` that minimises
    :func:`depth_consistency_cost` of ``k * depth`` under ``cameras``.

    Returns (k, info) with info = {"scale", "init", "cost_init", "cost", "used"} (+ "reason"
    when not used); ``used`` is False and k = init when the cameras have no baseline, the cost
    does not depend on k, keeps falling at the edge of the search (k -> 0 or infinity: no
    parallax left to measure) or is not lowered. ``images`` (V, 3, H, W) enable the colour
    term (weight ``w_rgb``), ``w_depth`` weighs the depth term.
    """
    if not (init > 0 and math.isfinite(init)):
        raise ValueError(f"init must be a positive finite scale, got {init}")
    if span <= 1:
        raise ValueError(f"span must be > 1, got {span}")
    info = {"scale": float(init), "init": float(init), "cost_init": None, "cost": None, "used": False}
    centres = cameras.centers.detach().double()
    base = (centres - centres.mean(0)).norm(dim=-1).max()
    d = depth.detach().double()
    good = torch.isfinite(d) & (d > 0)
    if not bool(good.any()) or not bool(base > 1e-6 * d[good].median() * init):
        info["reason"] = "no baseline"
        return float(init), info
    kw = dict(conf=conf, images=images, w_depth=w_depth, w_rgb=w_rgb, pixels=pixels, trunc=trunc, seed=seed)
    lo, hi = math.log(init / span), math.log(init * span)
    grid = torch.linspace(lo, hi, coarse, dtype=torch.float64)
    cost = depth_consistency_cost(depth, cameras, grid.exp(), **kw)
    c_init = float(depth_consistency_cost(depth, cameras, torch.tensor([init]), **kw)[0])
    info["cost_init"] = c_init
    if float(cost.max() - cost.min()) < 1e-3 * trunc:  # flat: the scale is unobservable here
        info.update(cost=c_init, reason="flat cost")
        return float(init), info
    b = int(cost.argmin())
    step = (hi - lo) / (coarse - 1)
    g2 = torch.linspace(float(grid[b]) - step, float(grid[b]) + step, fine, dtype=torch.float64)
    c2 = depth_consistency_cost(depth, cameras, g2.exp(), **kw)
    b2 = int(c2.argmin())
    k, c = float(g2[b2].exp()), float(c2[b2])
    if b in (0, coarse - 1):  # the cost keeps falling at the search edge: no interior optimum
        info.update(cost=c_init, reason="optimum at the search edge")
        return float(init), info
    if c >= c_init:  # never worse than where we started
        info["cost"] = c_init
        return float(init), info
    info.update(scale=k, cost=c, used=True)
    return k, info
