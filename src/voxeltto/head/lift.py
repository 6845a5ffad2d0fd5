"""Lift every pixel into world space: points with colour, feature and confidence weight.

The confidence DA3 predicts is ``1 + exp(x)`` (unbounded, >= 1). Weighting voxel means with it
directly would let one over-confident pixel dominate a voxel, so by default
(``head.voxel.weighting="sigmoid"``) it is mapped to ``w = 1 - 1 / conf = sigmoid(x)`` in (0, 1)
first (:func:`confidence_to_weight`). The paper's § Network Architecture weights the means with
kappa_l itself (``weighting="paper"``: the points' ``mean_weights``). Either way a voxel's
confidence k_v is the minimum over its points of ``1 - 1 / conf``: the paper's kappa_v = min kappa_l
under a monotone map, so the same point decides and the U-Net sees a value in (0, 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import backproject_depth, check_shape

__all__ = ["WEIGHTINGS", "PointCloud", "confidence_to_weight", "lift_points", "masked_depth",
           "percentile_mask", "pixel_footprint"]


def masked_depth(depth: Tensor, keep: Tensor) -> Tensor:
    """``depth`` with NaN where ``keep`` is False: such pixels have no valid depth, so they are not
    lifted and take no part in fits that sample valid depth (the user's masks, a lift filter)."""
    return torch.where(keep.to(depth.device), depth, torch.full_like(depth, float("nan")))

MIN_WEIGHT = 1e-6
WEIGHTINGS = ("sigmoid", "paper")  # what weights the voxel means (module doc)


@dataclass
class PointCloud:
    """P lifted pixels. points (P, 3) world; colors (P, 3) in [0, 1]; feats (P, C); weights (P,) in (0, 1];
    footprints (P,) or None: each pixel's footprint, the world length one pixel spans at its depth
    (z / sqrt(fx fy), same units as points), which :class:`~voxeltto.head.voxelize.Voxels` averages."""

    points: Tensor
    colors: Tensor
    feats: Tensor
    weights: Tensor
    footprints: Tensor | None = None
    mean_weights: Tensor | None = None
    """(P,) > 0: the weights of the voxel means (x_v, a_v, f_v, u_v) where they differ from
    ``weights`` (whose minimum stays k_v): the raw confidence kappa_l under
    ``head.voxel.weighting="paper"``; None: ``weights``."""

    def __len__(self) -> int:
        return self.points.shape[0]


def confidence_to_weight(conf: Tensor) -> Tensor:
    """DA3 depth confidence (>= 1) -> weight ``1 - 1/conf`` clamped to [1e-6, 1]."""
    return (1.0 - 1.0 / conf.clamp_min(1.0 + MIN_WEIGHT)).clamp(MIN_WEIGHT, 1.0)


def percentile_mask(conf: Tensor, percentile: float) -> Tensor:
    """(N, H, W) bool keeping, per view, the pixels at or above the ``percentile`` (0-100) of conf."""
    if not 0.0 <= percentile < 100.0:
        raise ValueError(f"confidence percentile must be in [0, 100), got {percentile}")
    n = conf.shape[0]
    flat = conf.reshape(n, -1)
    k = int(percentile / 100.0 * flat.shape[1])
    if k == 0:
        return torch.ones_like(conf, dtype=torch.bool)
    thr = flat.detach().kthvalue(k, dim=1).values  # k-th smallest; values tied with it go too
    return conf > thr.view(n, 1, 1)


def pixel_footprint(depth: Tensor, K: Tensor) -> Tensor:
    """(N, H, W) world length of one pixel at each pixel's depth: ``z / sqrt(fx fy)`` (K: (N, 3, 3))."""
    f = (K[:, 0, 0] * K[:, 1, 1]).clamp_min(1e-12).sqrt().to(depth)
    return depth / f.view(-1, 1, 1)


def lift_points(
    depth: Tensor,
    conf: Tensor,
    images: Tensor,
    feats: Tensor,
    cameras: Cameras,
    *,
    conf_percentile: float | None = None,
    mask: Tensor | None = None,
    weighting: str = "sigmoid",
) -> PointCloud:
    """Back-project the pixels of N views.

    depth: (N, H, W) camera z; conf: (N, H, W) DA3 confidence (>= 1; see module doc);
    images: (N, 3, H, W) in [0, 1]; feats: (N, C, H, W); cameras: N cameras of size H x W;
    conf_percentile: drop each view's pixels below this confidence percentile;
    mask: optional (N, H, W) bool of pixels to keep. Pixels with non-finite or non-positive
    depth are always dropped. Points are ordered view-major, then row-major. Every point carries
    its pixel footprint (:func:`pixel_footprint`, detached: a unit, not a quantity to train).
    weighting: "sigmoid" (the means weighted by ``1 - 1 / conf``) or "paper" (by conf; module doc).
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
    check_shape("depth", depth, None, None, None)
    if depth.dim() != 3:
        raise ValueError(f"depth must be (N, H, W), got {tuple(depth.shape)}")
    n, h, w = depth.shape
    if conf.shape != depth.shape:
        raise ValueError(f"conf {tuple(conf.shape)} must match depth {tuple(depth.shape)}")
    if images.shape != (n, 3, h, w):
        raise ValueError(f"images must be ({n}, 3, {h}, {w}), got {tuple(images.shape)}")
    if feats.dim() != 4 or feats.shape[0] != n or feats.shape[2:] != (h, w):
        raise ValueError(f"feats must be ({n}, C, {h}, {w}), got {tuple(feats.shape)}")
    if len(cameras) != n or (cameras.height, cameras.width) != (h, w):
        raise ValueError(
            f"cameras ({len(cameras)} of {cameras.height}x{cameras.width}) do not match depth {n}x{h}x{w}"
        )
    keep = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        if mask.shape != depth.shape:
            raise ValueError(f"mask {tuple(mask.shape)} must match depth {tuple(depth.shape)}")
        keep = keep & mask.bool()
    if conf_percentile is not None and conf_percentile > 0:
        keep = keep & percentile_mask(conf, conf_percentile)
    pts = backproject_depth(torch.where(keep, depth, torch.ones_like(depth)), cameras.K.to(depth),
                            cameras.w2c.to(depth))
    flat = keep.reshape(-1)
    idx = flat.nonzero().squeeze(1)
    return PointCloud(
        points=pts.reshape(-1, 3)[idx],
        colors=images.permute(0, 2, 3, 1).reshape(-1, 3)[idx],
        feats=feats.permute(0, 2, 3, 1).reshape(-1, feats.shape[1])[idx],
        weights=confidence_to_weight(conf).reshape(-1)[idx],
        footprints=pixel_footprint(depth.detach(), cameras.K).reshape(-1)[idx],
        mean_weights=conf.clamp_min(1.0).reshape(-1)[idx] if weighting == "paper" else None,
    )
