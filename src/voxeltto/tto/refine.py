"""Photometric refinement of the depth with the given cameras: a narrow plane sweep per pixel.

The scale fit (:mod:`voxeltto.tto.scale`) corrects each view's depth by one factor. What is
left is the VFM's per-pixel shape error, and with trusted cameras that error is observable:
lifted at its true depth a pixel lands, in another view that sees the same surface, on the same
colour. :func:`refine_depth` searches, for every pixel of every view, the factor ``f`` of its own
depth in ``[1 / span, span]`` (a log grid) that best re-projects its colour:

1. for each candidate, the colour error (mean absolute over RGB, truncated at ``trunc``) against
   each partner view; the *minimum* over partners, because a surface point only needs one other
   view that sees it (occlusions and the image borders hide it from the rest);
2. that cost averaged over a ``window`` x ``window`` neighbourhood (a single pixel's colour is
   ambiguous; a patch is not), as in window-based multi-view stereo;
3. the arg-min with a parabolic sub-step;
4. a ``smooth`` x ``smooth`` median of the resulting log-factor field. A per-pixel arg-min is
   right on most pixels and far off on a few (repeated texture, occlusion), and those few are
   what hurts once the points are rendered: a point lifted too near floats in front of the
   surface in every other view. The median removes isolated picks and keeps depth edges (on the
   procedural rooms it halves the rendered test-view depth error of the sweep alone).

A pixel keeps its input depth when its cost curve gives no clear answer: the minimum at the
grid's edge (the true depth lies outside the band), or not deeper than the curve's median by
more than ``distinct`` (a flat curve: textureless, or seen by no partner at any candidate; the
default only rejects flat curves: on the procedural rooms even weak texture ranks the
candidates right, and 0.01 already doubled the error). The colour term assumes brightness
constancy across views (Lambertian surfaces, fixed exposure), which holds for the procedural
scenes and calibrated captures; on photos with exposure changes it should stay off (the DA3
presets' default).

    depth_refined, info = refine_depth(depth, cameras, images)  # (V, H, W), same units
    keep, finfo = free_space_filter(depth_refined, cameras)     # (V, H, W) bool: pixels to lift

:func:`free_space_filter` then finds the points that cannot be where the depth puts them: a
point that lands clearly *in front of* the surface another view sees at that spot would hide that
surface from that view, which saw it (a free-space violation, as in visibility-based depth-map
fusion). A few such floaters, from pixels the sweep got wrong, cost far more in novel views than
their share of the pixels (each one covers the surface behind it), so the lift leaves them out.

Cost: ``steps * partners`` bilinear samples per pixel (41 * 7 for 8 views), chunked over the
candidate factors to bound memory; no gradients flow (the result is a fixed input to the head).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from voxeltto.core.cameras import Cameras

from .scale import MAX_PARTNERS, _partners, project_points

__all__ = ["free_space_filter", "refine_depth"]


def _copy_views(depth, out):
    """``depth`` copied: a tensor's clone, or every view of a stack into the stack ``out``."""
    if out is None:
        return depth.clone()
    for i in range(len(depth)):
        out[i] = depth[i]
    return out


def _box(x: Tensor, k: int, H: int, W: int) -> Tensor:
    """(S, H * W) maps -> their k x k means (at the borders over the pixels that exist)."""
    return F.avg_pool2d(x.reshape(-1, 1, H, W), k, 1, k // 2, count_include_pad=False).reshape(x.shape)


def _median_filter(x: Tensor, k: int) -> Tensor:
    """k x k median of a (H, W) map ignoring NaNs (replicated borders); NaN where the window has
    no finite value."""
    r = k // 2
    p = F.pad(x[None, None], (r, r, r, r), mode="replicate")[0, 0]
    win = p.unfold(0, k, 1).unfold(1, k, 1).reshape(*x.shape, k * k)
    return win.nanmedian(-1).values


def refine_depth(depth: Tensor, cameras: Cameras, images: Tensor, *, span: float = 1.5, steps: int = 41,
                 window: int = 3, smooth: int = 5, trunc: float = 0.3, distinct: float = 1e-3,
                 partners: int = MAX_PARTNERS, max_samples: int = 1 << 22, out=None) -> tuple[Tensor, dict]:
    """Per-pixel photometric refinement of ``depth`` within ``[depth / span, depth * span]``.

    depth: (V, H, W) camera z, already at the cameras' scale (NaN / <= 0: invalid, kept);
    cameras: the V (trusted) cameras of the views; images: (V, 3, H, W) in [0, 1]. ``steps``
    log-spaced candidate factors (odd, so the input depth is one of them), ``window`` the odd side
    of the averaging window, ``smooth`` the side of the median filter of the factors (1: none),
    ``distinct`` the least contrast (colour units) of a cost curve that counts as evidence,
    ``partners`` the most other views each view is compared with (spread over distance,
    :mod:`voxeltto.tto.scale`), ``max_samples`` bounds candidates x pixels per chunk (memory).
    Returns (refined depth (V, H, W), same dtype and device, and info {"changed": fraction of
    the valid pixels moved, "mean_abs_log": mean |log f| over the moved pixels, and the
    settings}).

    The views are read one at a time (``depth[i]``, ``images[j]``), so ``depth`` and ``images`` may
    also be :class:`~voxeltto.core.viewstack.ViewStack` s of the views on disk; then ``out`` (a
    stack of the same shape) receives the refined depth and is returned.
    """
    if len(depth.shape) != 3:
        raise ValueError(f"depth must be (V, H, W), got {tuple(depth.shape)}")
    V, H, W = depth.shape
    if images.shape != (V, 3, H, W):
        raise ValueError(f"images must be ({V}, 3, {H}, {W}) like the depth, got {tuple(images.shape)}")
    if len(cameras) != V or (cameras.height, cameras.width) != (H, W):
        raise ValueError(f"need {V} cameras of {H}x{W} images, got {len(cameras)} of "
                         f"{cameras.height}x{cameras.width}")
    if not span > 1:
        raise ValueError(f"span must be > 1, got {span}")
    if steps < 3 or steps % 2 == 0:
        raise ValueError(f"steps must be odd and >= 3 (the input depth is the middle one), got {steps}")
    for name, k in (("window", window), ("smooth", smooth)):
        if k < 1 or k % 2 == 0:
            raise ValueError(f"{name} must be odd and >= 1, got {k}")
    info = {"changed": 0.0, "mean_abs_log": 0.0, "span": span, "steps": steps, "window": window,
            "smooth": smooth}
    if V < 2:
        info["reason"] = "a single view has no partner"
        return _copy_views(depth, out), info

    dev = depth.device if isinstance(depth, Tensor) else torch.device("cpu")
    cams = cameras.to(device=dev, dtype=torch.float32)
    R, t, K = cams.w2c[:, :3, :3], cams.w2c[:, :3, 3], cams.K
    centres = cams.centers
    logf = torch.linspace(-math.log(span), math.log(span), steps, device=dev)
    P = H * W
    chunk = max(1, min(steps, max_samples // P))
    out = depth.clone() if out is None else out
    moved, total, abs_log = 0, 0, 0.0
    for i in range(V):
        di = depth[i].detach().float().reshape(-1)
        valid = torch.isfinite(di) & (di > 0)
        if not bool(valid.any()):
            out[i] = depth[i]
            continue
        z = torch.where(valid, di, torch.ones_like(di))
        origin, ray = cams[i].rays(normalize=False)  # one view's rays (memory flat in V): X = o + z * dir
        ray = ray.reshape(-1, 3) * z[:, None]
        origin = origin.reshape(-1, 3)[None]
        js = _partners(centres, i, partners)
        colour = images[i].detach().float().to(dev).reshape(3, 1, P)
        cost = torch.empty(steps, P, device=dev)
        seen = torch.zeros(steps, P, dtype=torch.bool, device=dev)  # by at least one partner
        for s0 in range(0, steps, chunk):
            f = logf[s0:s0 + chunk].exp()
            X = origin + f[:, None, None] * ray[None]  # (s, P, 3)
            best = torch.full((len(f), P), trunc, device=dev)
            for j in js:
                u, v, _, inside = project_points(X, R[j], t[j], K[j], H, W)
                grid = torch.stack([u / W * 2 - 1, v / H * 2 - 1], -1)[None]  # (1, s, P, 2)
                img_j = images[j].detach().float().to(dev)[None]
                cj = F.grid_sample(img_j, grid, mode="bilinear", padding_mode="border",
                                   align_corners=False)[0]  # (3, s, P)
                e = (cj - colour).abs().mean(0).clamp_max(trunc)
                best = torch.minimum(best, torch.where(inside, e, torch.full_like(e, trunc)))
                seen[s0:s0 + chunk] |= inside
            cost[s0:s0 + chunk] = best
        # A candidate no partner sees has no colour evidence: it is left out (NaN), not given a
        # fixed cost, which would let coverage rather than colour pick the depth. The patch cost
        # is the mean over the window's pixels that have evidence.
        seen &= valid  # an invalid pixel has no ray: it must not enter its neighbours' patches
        cost = torch.where(seen, cost, torch.zeros_like(cost))
        if window > 1:
            n_seen = _box(seen.float(), window, H, W)
            cost = _box(cost, window, H, W) / n_seen.clamp_min(1e-6)
            seen = n_seen > 0
        cost = torch.where(seen, cost, torch.full_like(cost, float("nan")))
        mn, b = torch.where(seen, cost, torch.full_like(cost, float("inf"))).min(0)
        cols = torch.arange(P, device=dev)
        med = cost.nanmedian(0).values
        bl, br = (b - 1).clamp_min(0), (b + 1).clamp_max(steps - 1)
        clear = ((med - mn > distinct) & (b > 0) & (b < steps - 1) & seen[b, cols] & seen[bl, cols]
                 & seen[br, cols])
        cl, cr = cost[bl, cols], cost[br, cols]
        curv = cl - 2 * mn + cr
        off = torch.where(curv > 1e-12, 0.5 * (cl - cr) / curv.clamp_min(1e-12), torch.zeros_like(curv))
        lf = logf[b] + off.clamp(-0.5, 0.5) * (logf[1] - logf[0])
        lf = torch.where(clear, lf, torch.zeros_like(lf))  # no evidence: keep the input depth
        lf = torch.where(valid, lf, torch.full_like(lf, float("nan")))
        if smooth > 1:
            lf = _median_filter(lf.reshape(H, W), smooth).reshape(-1)
        use = valid & torch.isfinite(lf)
        lf = torch.where(use, lf, torch.zeros_like(lf))
        out[i] = torch.where(use, di * lf.exp(), di).reshape(H, W).to(out.dtype)
        moved += int((use & (lf != 0)).sum())
        total += int(valid.sum())
        abs_log += float(lf[use].abs().sum())
    info["changed"] = moved / max(total, 1)
    info["mean_abs_log"] = abs_log / max(moved, 1)
    return out, info


def free_space_filter(depth: Tensor, cameras: Cameras, *, tau: float = 0.05, min_views: int = 1,
                      partners: int = MAX_PARTNERS, out=None) -> tuple[Tensor, dict]:
    """Which pixels to lift: those whose point violates the free space of fewer than ``min_views``
    other views.

    depth: (V, H, W) camera z (NaN / <= 0: invalid, never kept); cameras: the V cameras. Pixel p of
    view i lifts to X; for each partner j that X projects into, X violates j's free space when its
    depth in j is below ``(1 - tau)`` times the *nearest* depth view j has within one pixel of the
    projection (the 3x3 minimum, so a point on a depth edge is not blamed for a one-pixel
    misregistration). Points behind j's surface are merely occluded there and never count.
    Returns ((V, H, W) bool keep, info {"dropped": fraction of the valid pixels dropped, "tau",
    "min_views"}). As :func:`refine_depth`, ``depth`` may be a view stack; then ``out`` (a bool
    stack) receives the keep mask and is returned.
    """
    if len(depth.shape) != 3:
        raise ValueError(f"depth must be (V, H, W), got {tuple(depth.shape)}")
    V, H, W = depth.shape
    if len(cameras) != V or (cameras.height, cameras.width) != (H, W):
        raise ValueError(f"need {V} cameras of {H}x{W} images, got {len(cameras)} of "
                         f"{cameras.height}x{cameras.width}")
    if not 0 < tau < 1:
        raise ValueError(f"tau must be in (0, 1), got {tau}")
    if min_views < 1:
        raise ValueError(f"min_views must be >= 1, got {min_views}")
    dev = depth.device if isinstance(depth, Tensor) else torch.device("cpu")

    def view(j: int) -> tuple[Tensor, Tensor]:  # (depth, valid) of one view
        dj = depth[j].detach().float().to(dev)
        return dj, torch.isfinite(dj) & (dj > 0)

    def near(j: int) -> Tensor:  # nearest surface within one pixel; invalid pixels see nothing
        dj, vj = view(j)
        far = torch.where(vj, dj, torch.full_like(dj, float("inf")))
        return -F.max_pool2d(-far[None, None], 3, 1, 1)[0, 0]

    info = {"dropped": 0.0, "tau": tau, "min_views": min_views}
    keep = torch.zeros((V, H, W), dtype=torch.bool, device=dev) if out is None else out
    if V < 2:
        for i in range(V):
            keep[i] = view(i)[1]
        return keep, info
    cams = cameras.to(device=dev, dtype=torch.float32)
    R, t, K = cams.w2c[:, :3, :3], cams.w2c[:, :3, 3], cams.K
    # one view's rays and votes at a time, partners' nearest surfaces on the fly: beyond the
    # input and the output, memory does not grow with the number of views
    centres = cams.centers
    n_valid = n_dropped = 0
    for i in range(V):
        d_i, valid_i = view(i)
        z_i = torch.where(valid_i, d_i, torch.ones_like(d_i)).reshape(-1, 1)
        origin, ray = cams[i].rays(normalize=False)
        X = origin.reshape(-1, 3) + ray.reshape(-1, 3) * z_i
        votes = torch.zeros(H * W, device=dev)
        for j in _partners(centres, i, partners):
            u, v, z, inside = project_points(X, R[j], t[j], K[j], H, W)
            seen = near(j)[v.clamp(0, H - 1).long(), u.clamp(0, W - 1).long()]
            votes += (inside & (z < (1 - tau) * seen)).float()
        k_i = valid_i & (votes.reshape(H, W) < min_views)
        keep[i] = k_i
        n_valid += int(valid_i.sum())
        n_dropped += int((valid_i & ~k_i).sum())
    info["dropped"] = n_dropped / max(n_valid, 1)
    return keep, info
