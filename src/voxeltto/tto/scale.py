"""The depth scale that makes predicted depth agree with the *given* cameras across views.

After TTO the VFM's depth is mapped into the user's units by the scale of the trajectory
alignment (first camera + mean centre distance, :mod:`voxeltto.tto.align`). That scale comes
from the *predicted* camera translations, the least reliable part of the prediction, and a
wrong depth scale misplaces every lifted point once the depth is lifted with the given cameras.
The given cameras fix the scale themselves: lifted with the right factor ``k``, a pixel of view
``i`` lands in view ``j`` at the depth that view ``j`` predicts there; with a wrong factor the
fixed baselines put it elsewhere. :func:`fit_depth_scale` lets every sampled pixel vote for
the ``k`` that minimises its own disagreement and takes the median vote (a coarse log grid,
then a fine one around it).

    k, info = fit_depth_scale(depth_user, given_cameras, images=images, w_depth=0.0)
    k_v, _ = fit_view_scales(depth_user * k, given_cameras, images=images)  # (V,) per view
    depth_user = depth_user * k * k_v[:, None, None]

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
import torch.nn.functional as F
from torch import Tensor

from voxeltto.core.cameras import Cameras

__all__ = ["depth_consistency_cost", "fit_depth_scale", "fit_view_scales", "project_points"]


def _samples(depth: Tensor, conf: Tensor | None, n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Up to ``n`` valid pixel indices per view (the most confident half when conf is given).
    Returns (V, n) flat indices and a (V, n) validity mask."""
    V = depth.shape[0]
    k = min(n, math.prod(depth.shape[1:]))
    idx, ok = [], []
    for v in range(V):  # one view at a time (the generator's stream is the same): memory flat in V
        flat = depth[v].reshape(-1)
        valid = torch.isfinite(flat) & (flat > 0)
        score = torch.rand(flat.shape[0], generator=gen, dtype=torch.float64).to(flat.device)
        if conf is not None:  # prefer confident pixels: rank by confidence, break ties randomly
            c = conf[v].reshape(-1).double()
            score = score + (c >= c.nanmedian()).double()
        top = torch.where(valid, score, torch.full_like(score, -1.0)).topk(k)
        idx.append(top.indices)
        ok.append(top.values >= 0)
    return torch.stack(idx), torch.stack(ok)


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
    caps = w_depth * trunc + w_rgb * trunc
    total = torch.zeros(scales.numel(), dtype=torch.float64)
    count = 0
    for _, _, c, ok in _pair_terms(depth, cameras, scales, conf, images, w_depth, w_rgb, pixels, trunc,
                                   trunc_rgb, seed):
        total += torch.where(torch.isfinite(c), c, torch.full_like(c, caps))[:, ok].sum(1).cpu()
        count += int(ok.sum())
    return total / max(count, 1)


MAX_PARTNERS = 7  # other views each view is compared with: the cost is O(V * this), not O(V^2)


def _partners(centres: Tensor, i: int, k: int) -> list[int]:
    """All other views, or with more than ``k`` of them ``k`` spread evenly over the others sorted by
    centre distance from view i (near ones overlap most, far ones give the most parallax)."""
    others = [j for j in range(len(centres)) if j != i]
    if len(others) <= k:
        return others
    dist = (centres[others] - centres[i]).norm(dim=-1)
    order = [others[int(t)] for t in torch.argsort(dist, stable=True)]
    picks = torch.linspace(0, len(order) - 1, k).round().long().tolist()
    return [order[t] for t in dict.fromkeys(picks)]


def project_points(X: Tensor, R: Tensor, t: Tensor, K: Tensor, H: int, W: int
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """World points ``X`` (..., 3) into one camera (w2c ``R`` (3, 3), ``t`` (3,), pixel ``K``).

    Returns (u, v, z, inside), each (...): pixel coordinates (pixel centres at +0.5), camera z
    (1 for points behind the camera, so divisions stay finite) and whether the point is in front
    and inside the H x W image."""
    pc = torch.einsum("ab,...b->...a", R, X) + t
    z = pc[..., 2]
    front = z > 1e-9
    zs = torch.where(front, z, torch.ones_like(z))
    u = K[0, 0] * pc[..., 0] / zs + K[0, 2]
    v = K[1, 1] * pc[..., 1] / zs + K[1, 2]
    return u, v, zs, front & (u >= 0) & (u < W) & (v >= 0) & (v < H)


def _detached(x):
    """A tensor detached, or a view-indexed stack (read per view) as it is."""
    return x.detach() if isinstance(x, Tensor) else x


def _pair_terms(depth, cameras, scales, conf, images, w_depth, w_rgb, pixels, trunc, trunc_rgb, seed):
    """Yields (i, j, cost (S, P), sampled (P,)) for every view i and its partners j: the capped terms of
    the sampled pixels of view i in view j, NaN where the point is not seen by j at that scale
    (outside, behind, or on invalid depth for the depth term)."""
    V, H, W = depth.shape
    if len(cameras) != V or (cameras.height, cameras.width) != (H, W):
        raise ValueError(f"need {V} cameras of {H}x{W} images, got {len(cameras)} of "
                         f"{cameras.height}x{cameras.width}")
    if V < 2:
        raise ValueError("the depth scale needs at least 2 views")
    scales = scales.to(torch.float64).reshape(-1)
    if not bool((scales > 0).all()):
        raise ValueError("scales must be positive")
    # depth, conf and images are read one view at a time (``d[i]``), in float64 only there (exact):
    # a tensor or a :class:`~voxeltto.core.viewstack.ViewStack` of the views on disk
    d = _detached(depth)
    dev = d[0].device
    w2c = cameras.w2c.detach().to(torch.float64).to(dev)
    K = cameras.K.detach().to(torch.float64).to(dev)
    scales = scales.to(dev)
    gen = torch.Generator().manual_seed(seed)
    idx, ok = _samples(d, None if conf is None else _detached(conf), pixels, gen)
    ys = (idx // W).to(torch.float64) + 0.5
    xs = (idx % W).to(torch.float64) + 0.5
    di = torch.stack([d[v].reshape(-1)[idx[v]] for v in range(V)]).to(torch.float64)  # (V, P)
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    C = -torch.einsum("vji,vj->vi", R, t)  # centres
    K_inv = torch.linalg.inv(K)

    def rays_w(i: int) -> Tensor:  # camera-z rays of view i's samples, world frame: X(k) = C_i + k d_i ray
        pix = torch.stack([xs[i:i + 1], ys[i:i + 1], torch.ones_like(xs[i:i + 1])], -1)  # (1, P, 3)
        rays_c = torch.einsum("vij,vpj->vpi", K_inv[i:i + 1], pix)
        return torch.einsum("vji,vpj->vpi", R[i:i + 1], rays_c)[0]  # R^T ray
    use_rgb = images is not None and w_rgb > 0
    if use_rgb:  # one view at a time in float64: no float64 copy of every image at once
        img = _detached(images)

        def view64(j: int) -> Tensor:
            return img[j][None].to(device=dev, dtype=torch.float64)
    for i in range(V):
        if use_rgb:
            col_i = torch.gather(view64(i).reshape(3, -1), 1, idx[i][None].expand(3, -1))  # (3, P)
        X = C[i] + scales[:, None, None] * (di[i, :, None] * rays_w(i))[None]  # (S, P, 3)
        for j in _partners(C, i, MAX_PARTNERS):
            u, v, zs, inside = project_points(X, R[j], t[j], K[j], H, W)
            cost = torch.zeros_like(zs)
            seen = inside
            if w_depth > 0:
                pix_j = v.clamp(0, H - 1).long() * W + u.clamp(0, W - 1).long()
                dj = d[j].reshape(-1)[pix_j].to(torch.float64)
                seen = seen & torch.isfinite(dj) & (dj > 0)
                dj = torch.where(seen, dj, torch.ones_like(dj))
                r = (torch.log(zs) - torch.log(dj * scales[:, None])).abs()
                cost = cost + w_depth * r.clamp_max(trunc)
            if use_rgb:
                grid = torch.stack([u / W * 2 - 1, v / H * 2 - 1], -1)[None]  # (1, S, P, 2)
                cj = F.grid_sample(view64(j), grid, mode="bilinear", padding_mode="border",
                                   align_corners=False)[0]  # (3, S, P)
                e = (cj - col_i[:, None]).abs().mean(0).clamp_max(trunc_rgb)
                cost = cost + w_rgb * e * (trunc / trunc_rgb)  # both terms on the same [0, trunc] range
            yield i, j, torch.where(seen, cost, torch.full_like(cost, float("nan"))), ok[i]


def _pair_votes(c: Tensor, ok: Tensor, log_grid: Tensor, distinct: float) -> Tensor:
    """The log-scales voted by one (view, partner) pair's cost curves (S, P) over its sampled
    pixels ``ok``: the curves with a clear interior minimum, seen at the minimum and both grid
    neighbours, not at the grid's edge, and deeper than the curve's median (over the scales where
    it is seen) by ``distinct``."""
    n = len(log_grid)
    c = c[:, ok]
    finite = torch.isfinite(c)
    mn, b = torch.where(finite, c, torch.full_like(c, float("inf"))).min(0)
    inner = (b > 0) & (b < n - 1)
    bl, br = (b - 1).clamp_min(0), (b + 1).clamp_max(n - 1)
    cols = torch.arange(c.shape[1], device=c.device)
    nb = finite[bl, cols] & finite[br, cols]
    sharp = c.nanmedian(0).values - mn > distinct
    good = inner & nb & sharp & torch.isfinite(mn)
    return log_grid.to(c.device)[b[good]]


def _votes(pairs, log_grid: Tensor, distinct: float) -> tuple[Tensor, Tensor]:
    """The votes of every pair (:func:`_pair_votes`). Returns (votes, the source view of each vote)."""
    out, src = [], []
    for i, _, c, ok in pairs:
        out.append(_pair_votes(c, ok, log_grid, distinct))
        src.append(torch.full((len(out[-1]),), i, dtype=torch.long, device=c.device))
    if not out:
        return log_grid.new_zeros(0), torch.zeros(0, dtype=torch.long)
    return torch.cat(out), torch.cat(src)


def fit_view_scales(depth: Tensor, cameras: Cameras, *, span: float = 1.5, steps: int = 41,
                    images: Tensor | None = None, conf: Tensor | None = None, w_depth: float = 0.0,
                    w_rgb: float = 1.0, pixels: int = 2048, trunc: float = 0.2, distinct: float = 0.1,
                    min_votes: int = 32, seed: int = 0) -> tuple[Tensor, dict]:
    """Per-view factors ``k_v`` in ``[1 / span, span]`` for a depth that is already at about the
    right global scale (:func:`fit_depth_scale`): the median vote of each view's own pixels.

    With the colour term alone (the default) a pixel's cost depends only on its own view's
    depth, so each view's vote measures that view's scale error against the given cameras; a
    weak VFM's views disagree in scale by 10-30 %. Views with fewer than ``min_votes`` votes
    keep 1. Returns ((V,) float64 factors, info {"scales", "votes"}).
    """
    if span <= 1:
        raise ValueError(f"span must be > 1, got {span}")
    V = depth.shape[0]
    grid = torch.linspace(-math.log(span), math.log(span), steps, dtype=torch.float64)
    k = torch.ones(V, dtype=torch.float64)
    counts = [0] * V
    mine: list[Tensor] = []  # the votes of the current view: its pairs come one after the other

    def close(v: int) -> None:
        votes = torch.cat(mine) if mine else grid.new_zeros(0)
        counts[v] = len(votes)
        if len(votes) >= min_votes:
            k[v] = float(votes.median().exp())
        mine.clear()

    cur = None  # views are closed as they finish, so memory does not grow with the number of views
    for i, _, c, ok in _pair_terms(depth, cameras, grid.exp(), conf, images, w_depth, w_rgb, pixels, trunc,
                                   0.3, seed):
        if cur is not None and i != cur:
            close(cur)
        cur = i
        mine.append(_pair_votes(c, ok, grid, distinct * trunc))
    if cur is not None:
        close(cur)
    return k, {"scales": [round(float(x), 5) for x in k], "votes": counts}


def fit_depth_scale(depth: Tensor, cameras: Cameras, init: float = 1.0, *, span: float = 32.0,
                    conf: Tensor | None = None, images: Tensor | None = None, w_depth: float = 1.0,
                    w_rgb: float = 1.0, coarse: int = 65, fine: int = 25, pixels: int = 2048,
                    trunc: float = 0.2, distinct: float = 0.1, min_votes: int = 32,
                    seed: int = 0) -> tuple[float, dict]:
    """The factor ``k`` in ``[init / span, init * span]`` that best reconciles ``k * depth``
    with ``cameras`` (the terms of :func:`depth_consistency_cost`).

    Each sampled pixel votes, in each other view that sees it, for the scale that minimises its
    cost curve there, when that curve has a clear interior minimum (its median minus its minimum
    exceeds ``distinct * trunc``); k is the median vote, on a coarse log grid and then on a fine
    one around it. Voting, rather than minimising the mean cost, keeps the optimum sharp when
    the depth map's shape is imperfect, and ignores textureless pixels (flat curves) and the
    parallax-free limit k -> infinity that a mean cost drifts towards with short baselines.

    Returns (k, info) with info = {"scale", "init", "votes", "cost_init", "cost", "used"}
    (+ "reason" when not used): ``used`` is False and k = init when the cameras have no
    baseline or fewer than ``min_votes`` pixels vote. ``images`` (V, 3, H, W) enable the colour
    term (weight ``w_rgb``), ``w_depth`` weighs the depth term.
    """
    if not (init > 0 and math.isfinite(init)):
        raise ValueError(f"init must be a positive finite scale, got {init}")
    if span <= 1:
        raise ValueError(f"span must be > 1, got {span}")
    info: dict = {"scale": float(init), "init": float(init), "votes": 0, "cost_init": None, "cost": None,
                  "used": False}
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
    kp = (conf, images, w_depth, w_rgb, pixels, trunc, 0.3, seed)
    votes, _ = _votes(_pair_terms(depth, cameras, grid.exp(), *kp), grid, distinct * trunc)
    if len(votes) < min_votes:
        info.update(votes=len(votes), reason=f"only {len(votes)} pixels with a clear optimum")
        return float(init), info
    centre = float(votes.median())
    step = (hi - lo) / (coarse - 1)
    g2 = torch.linspace(centre - 2 * step, centre + 2 * step, fine, dtype=torch.float64)
    v2, _ = _votes(_pair_terms(depth, cameras, g2.exp(), *kp), g2, distinct * trunc)
    if len(v2) >= min_votes:
        centre, votes = float(v2.median()), v2
    k = math.exp(centre)
    cost = depth_consistency_cost(depth, cameras, torch.tensor([init, k]), **kw)
    info.update(scale=k, votes=len(votes), cost_init=float(cost[0]), cost=float(cost[1]), used=True)
    return k, info
