"""Depth metrics: RMSE, AbsRel and delta accuracies on valid ground-truth pixels.

Scale policy (say which one a table used):

* ``scale="none"``: compare as is. Use after TTO, whose cameras already carry the given scale.
* ``scale="median"``: one factor for the whole set, ``s = median(gt) / median(pred)`` over all valid
  pixels of all views (per-sequence median scaling, as MonST3R's ``depth_evaluation``).
* ``scale=<float or 0-d tensor>``: a given factor, e.g. the Umeyama Sim(3) scale of the cameras,
  ``pose_errors(pred_w2c, gt_w2c, align="umeyama")["scale"]`` (it maps predicted to ground-truth
  units, so it multiplies predicted depth).

The prediction is multiplied by ``s`` before every metric. Valid pixels: ``mask`` (if given), finite
ground truth, ``gt > min_depth`` and ``gt < max_depth`` (if given). Metrics are computed per view on
its valid pixels and then averaged over views that have any (``per_view`` keeps them).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["depth_metrics", "valid_depth_mask", "median_scale", "DELTA_THRESHOLDS"]

DELTA_THRESHOLDS = (1.05, 1.10, 1.25)


def _check(pred: Tensor, gt: Tensor, mask: Tensor | None) -> None:
    if not isinstance(pred, Tensor) or not isinstance(gt, Tensor):
        raise ValueError("depth metrics take torch tensors")
    if gt.dim() != 3:
        raise ValueError(f"depth maps must be (N, H, W), got ground truth {tuple(gt.shape)}")
    if pred.shape != gt.shape:
        raise ValueError(f"predicted depth {tuple(pred.shape)} and ground truth {tuple(gt.shape)} "
                         "differ in shape")
    if mask is not None and mask.shape != gt.shape:
        raise ValueError(f"mask {tuple(mask.shape)} must match the depth maps {tuple(gt.shape)}")


def valid_depth_mask(gt: Tensor, mask: Tensor | None = None, *, min_depth: float = 0.0,
                     max_depth: float | None = None) -> Tensor:
    """(N, H, W) bool: finite ``gt`` in (min_depth, max_depth), and ``mask`` when given."""
    valid = torch.isfinite(gt) & (gt > min_depth)
    if max_depth is not None:
        valid &= gt < max_depth
    if mask is not None:
        valid &= mask.bool()
    return valid


def median_scale(pred: Tensor, gt: Tensor, valid: Tensor) -> Tensor:
    """median(gt) / median(pred) over the ``valid`` pixels of all views (0-d, float64)."""
    # numpy's median (mean of the two middle values), not torch's lower median
    mp = float(np.median(pred[valid].detach().double().cpu().numpy()))
    mg = float(np.median(gt[valid].detach().double().cpu().numpy()))
    if not mp > 0:
        raise ValueError(f"median scaling needs a positive median predicted depth, got {mp}")
    return torch.tensor(mg / mp, dtype=torch.float64)


def depth_metrics(pred: Tensor, gt: Tensor, mask: Tensor | None = None, *,
                  scale: str | float | Tensor = "none", min_depth: float = 0.0,
                  max_depth: float | None = None, rmse_factor: float = 1.0, per_view: bool = False) -> dict:
    """Depth errors of ``pred`` against ``gt`` (both (N, H, W) camera z) on valid pixels.

    Returns a dict of floats: ``rmse`` (times ``rmse_factor``, e.g. 100 for metres -> cm),
    ``abs_rel`` (mean |s pred - gt| / gt), ``delta_1.05``, ``delta_1.10``, ``delta_1.25`` (fraction
    of pixels with max(s pred / gt, gt / s pred) < threshold), ``scale`` (the s applied) and
    ``views`` (how many views had valid pixels); with ``per_view`` also ``per_view`` = a dict of
    (N,) lists (NaN for a view without valid pixels). Computed in float64. A non-finite prediction
    on a valid pixel raises ``ValueError``; a non-positive one counts as failing every delta.
    """
    _check(pred, gt, mask)
    valid = valid_depth_mask(gt, mask, min_depth=min_depth, max_depth=max_depth)
    if not bool(valid.any()):
        raise ValueError("depth metrics: no valid ground-truth pixels (check the mask and depth range)")
    bad = (~torch.isfinite(pred)) & valid
    if bool(bad.any()):
        raise ValueError(f"predicted depth has {int(bad.sum())} non-finite value(s) on valid pixels")
    if isinstance(scale, str):
        if scale == "none":
            s = torch.ones((), dtype=torch.float64)
        elif scale == "median":
            s = median_scale(pred, gt, valid)
        else:
            raise ValueError(f"scale must be 'none', 'median' or a number, got {scale!r}")
    else:
        s = torch.as_tensor(scale, dtype=torch.float64)
        if s.numel() != 1 or not bool(torch.isfinite(s)) or not bool(s > 0):
            raise ValueError(f"a given depth scale must be one positive finite number, got {scale!r}")
        s = s.reshape(())
    p = pred.double() * s.to(pred.device)
    g = gt.double()
    names = ["rmse", "abs_rel"] + [f"delta_{t:.2f}" for t in DELTA_THRESHOLDS]
    rows: dict[str, list[float]] = {k: [] for k in names}
    for i in range(g.shape[0]):
        v = valid[i]
        if not bool(v.any()):
            for k in names:
                rows[k].append(float("nan"))
            continue
        pi, gi = p[i][v], g[i][v]
        err = pi - gi
        rows["rmse"].append(float(err.pow(2).mean().sqrt()) * rmse_factor)
        rows["abs_rel"].append(float((err.abs() / gi).mean()))
        pos = pi > 0
        ratio = torch.where(pos, torch.maximum(pi / gi, gi / pi.clamp_min(1e-300)),
                            torch.full_like(pi, float("inf")))
        for t in DELTA_THRESHOLDS:
            rows[f"delta_{t:.2f}"].append(float((ratio < t).double().mean()))
    has = [i for i in range(g.shape[0]) if bool(valid[i].any())]
    out: dict = {k: sum(rows[k][i] for i in has) / len(has) for k in names}
    out["scale"] = float(s)
    out["views"] = len(has)
    if per_view:
        out["per_view"] = rows
    return out
