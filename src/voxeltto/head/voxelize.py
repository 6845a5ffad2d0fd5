"""Confidence-weighted voxel aggregation of lifted points.

For every occupied voxel v (grid index floor(p / voxel_size)):

* x_v = sum(w p) / sum(w)  (the weighted mean point, not the voxel centre),
* a_v, f_v: the same weighted means of colour and feature,
* k_v = min of w over its points (a voxel is as trustworthy as its worst pixel),
* with the points' ``mean_weights`` (``head.voxel.weighting="paper"``) those weight the means
  instead of w; k_v stays the minimum of w,
* u_v = sum(w u) / sum(w): the weighted mean pixel footprint u = z / sqrt(fx fy) of its points
  (the world length a pixel of the views that made the voxel spans; when the clouds carry it).

This differs on purpose from VolSplat (unweighted mean) and AnySplat (softmax of a learned
logit): the VFM's own confidence decides, and it stays differentiable in p, a, f and w (the
assignment itself is piecewise constant).

Determinism: voxels are ordered by their sorted integer key; reductions are sort + segment
reductions (no atomics), accumulated in float64, so results are identical across runs, and
across view-chunk sizes up to float64 rounding (invisible after the cast back to float32).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import Tensor

from voxeltto.core.cameras import Cameras

from .lift import PointCloud, lift_points

__all__ = ["Voxels", "VoxelAccumulator", "voxelize", "lift_and_voxelize", "voxel_keys", "decode_keys"]

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


@dataclass
class Voxels:
    """V occupied voxels.

    coords: (V, 3) int64 grid index; centers: (V, 3) weighted mean point x_v; colors: (V, 3);
    feats: (V, C); conf: (V,) min point weight k_v; weight_sum: (V,) sum of weights;
    counts: (V,) int64 points per voxel; voxel_size: edge length in the same units as centers;
    footprint: (V,) weighted mean pixel footprint u_v (same units), or None when the points had none.
    """

    coords: Tensor
    centers: Tensor
    colors: Tensor
    feats: Tensor
    conf: Tensor
    weight_sum: Tensor
    counts: Tensor
    voxel_size: float
    footprint: Tensor | None = None

    def __len__(self) -> int:
        return self.coords.shape[0]


def voxel_keys(coords: Tensor) -> Tensor:
    """(P, 3) int64 grid indices -> (P,) int64 keys whose order is lexicographic (x, y, z)."""
    if coords.numel() and (int(coords.min()) < -_OFF or int(coords.max()) >= _OFF):
        raise ValueError(
            f"voxel grid index out of range [-{_OFF}, {_OFF}): the scene spans more than 2^21 voxels "
            "per axis; use a larger voxel size or normalise the scene"
        )
    c = coords + _OFF
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def decode_keys(keys: Tensor) -> Tensor:
    """Inverse of :func:`voxel_keys`: (V,) -> (V, 3) int64."""
    return torch.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], 1) - _OFF


def _segments(keys: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Unique sorted keys, the stable order that groups equal keys, and segment lengths."""
    uniq, inv, counts = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
    order = torch.argsort(inv, stable=True)
    return uniq, order, counts


class VoxelAccumulator:
    """Streams point chunks into voxel sums so memory follows the voxel count.

    acc = VoxelAccumulator(0.002); acc.add(cloud_a); acc.add(cloud_b); voxels = acc.result()

    State (V voxels so far, sorted by :func:`voxel_keys`): keys (V,) int64; sums (V, 7 + C) of
    [w, w p, w a, w f] in ``accum_dtype`` (clouds with pixel footprints: (V, 8 + C), w u before the
    features); mins (V,) min w; counts (V,) int64. Each add sorts
    its own points, segment-reduces them and merges with the state (sort of V + V_window keys),
    so memory is O(V), not O(points), and long sequences stream window by window
    (:meth:`add_points` validates each window).
    """

    def __init__(self, voxel_size: float, *, accum_dtype: torch.dtype = torch.float64) -> None:
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.accum_dtype = accum_dtype
        self.keys: Tensor | None = None
        self.sums: Tensor | None = None  # (V, 1 + 3 + 3 [+ 1] + C): sum w, w p, w a, [w u,] w f
        self.mins: Tensor | None = None
        self.counts: Tensor | None = None
        self.has_fp: bool | None = None  # the clouds carry pixel footprints (set by the first)
        self.out_dtype: torch.dtype | None = None
        self.feat_dim: int | None = None
        self.device: torch.device | None = None

    def add(self, cloud: PointCloud) -> None:
        p, a, f, w = cloud.points, cloud.colors, cloud.feats, cloud.weights
        has_fp = cloud.footprints is not None
        if self.feat_dim is None:
            self.feat_dim, self.out_dtype, self.device = f.shape[1], p.dtype, p.device
            self.has_fp = has_fp
        elif f.shape[1] != self.feat_dim:
            raise ValueError(f"feature width changed between chunks: {self.feat_dim} -> {f.shape[1]}")
        elif has_fp != self.has_fp:
            raise ValueError("some chunks carry pixel footprints and some do not: "
                             "lift every chunk the same way")
        if len(cloud) == 0:
            return
        if bool((w <= 0).any()):
            raise ValueError("point weights must be positive")
        wm = w if cloud.mean_weights is None else cloud.mean_weights  # the means' weights
        if cloud.mean_weights is not None and bool((wm <= 0).any()):
            raise ValueError("point mean weights must be positive")
        coords = torch.floor(p.detach().double() / self.voxel_size).long()
        keys = voxel_keys(coords)
        dt = self.accum_dtype
        wd = wm.to(dt)[:, None]
        fp = [wd * cloud.footprints.detach().to(dt)[:, None]] if has_fp else []
        data = torch.cat([wd, wd * p.to(dt), wd * a.to(dt), *fp, wd * f.to(dt)], dim=1)
        uniq, order, lengths = _segments(keys)
        sums = torch.segment_reduce(data[order], "sum", lengths=lengths, axis=0, unsafe=True)
        mins = torch.segment_reduce(w.to(dt)[order], "min", lengths=lengths, axis=0, unsafe=True)
        self._merge(uniq, sums, mins, lengths)

    def add_points(self, points: Tensor, colors: Tensor, feats: Tensor, weights: Tensor,
                   footprints: Tensor | None = None) -> None:
        """Validated :meth:`add` for one window of lifted points (the long-sequence entry point).

        points: (P, 3) world, in the frame every window shares (chain the window's Sim(3) first);
        colors: (P, 3); feats: (P, C); weights: (P,) > 0 (``confidence_to_weight`` of the VFM's
        confidence); footprints: optional (P,) pixel footprints (every window or none). P may be
        0. Every window must have the same C, dtype and device as the first; a mismatch raises
        ``ValueError`` naming the input. Only per-voxel sums are kept, so the window's tensors
        can be freed as soon as this returns (under ``torch.no_grad``; with autograd the sums keep
        the window's graph alive).

        The result is exactly :func:`voxelize` of the concatenation of all windows, points that
        overlapping windows both contain counted twice: sum w, sum w p, sum w a, sum w f are added
        and min w, count merged per voxel key, in ``accum_dtype`` (float64), so the window order
        and split change only the float64 summation order (~1e-16 relative, below float32's ulp).
        """
        if not isinstance(points, Tensor) or points.dim() != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be a (P, 3) tensor, got {_shape(points)}")
        P = points.shape[0]
        checks = [("colors", colors, (P, 3)), ("weights", weights, (P,))]
        if footprints is not None:
            checks.append(("footprints", footprints, (P,)))
        for name, x, want in checks:
            if not isinstance(x, Tensor) or tuple(x.shape) != want:
                raise ValueError(f"{name} must have shape {want} to match points, got {_shape(x)}")
        if not isinstance(feats, Tensor) or feats.dim() != 2 or feats.shape[0] != P:
            raise ValueError(f"feats must have shape ({P}, C) to match points, got {_shape(feats)}")
        for name, x in (("points", points), ("colors", colors), ("feats", feats), ("weights", weights)):
            if not x.is_floating_point():
                raise ValueError(f"{name} must be floating point, got {x.dtype}")
            if x.dtype != points.dtype or x.device != points.device:
                raise ValueError(f"{name} is {x.dtype} on {x.device}, points are {points.dtype} on "
                                 f"{points.device}; pass one dtype and device")
        if self.feat_dim is not None:
            if feats.shape[1] != self.feat_dim:
                raise ValueError(f"feats of this window have width {feats.shape[1]}, earlier windows "
                                 f"{self.feat_dim}: every window must use the same feature width")
            if points.dtype != self.out_dtype or points.device != self.device:
                raise ValueError(f"this window is {points.dtype} on {points.device}, earlier windows "
                                 f"{self.out_dtype} on {self.device}; pass one dtype and device")
        if P and not bool(torch.isfinite(points).all()):
            raise ValueError("points contain NaN or inf; drop invalid pixels before accumulating "
                             "(lift_points does)")
        self.add(PointCloud(points, colors, feats, weights, footprints))

    @property
    def num_voxels(self) -> int:
        """Occupied voxels so far (the state's row count)."""
        return 0 if self.keys is None else int(self.keys.shape[0])

    def state_nbytes(self) -> int:
        """Bytes held by the running sums: O(voxels), independent of how many points were added."""
        return sum(int(t.numel() * t.element_size()) for t in (self.keys, self.sums, self.mins, self.counts)
                   if t is not None)

    def merge(self, other: VoxelAccumulator) -> None:
        """Add another accumulator's sums into this one (e.g. another rank's windows): the result is
        that of adding both accumulators' points to one (same voxel size, features and footprints)."""
        if other.feat_dim is None:  # nothing was ever added there
            return
        if other.voxel_size != self.voxel_size:
            raise ValueError(f"voxel sizes differ: {self.voxel_size} vs {other.voxel_size}")
        if self.feat_dim is None:
            self.feat_dim, self.out_dtype, self.device = other.feat_dim, other.out_dtype, other.device
            self.has_fp = other.has_fp
        elif (other.feat_dim, other.has_fp) != (self.feat_dim, self.has_fp):
            raise ValueError("the accumulators hold different point layouts (feature width or footprints)")
        if other.keys is not None:
            self._merge(other.keys.to(self.device), other.sums.to(self.device, self.accum_dtype),
                        other.mins.to(self.device, self.accum_dtype), other.counts.to(self.device))

    def _merge(self, keys: Tensor, sums: Tensor, mins: Tensor, counts: Tensor) -> None:
        if self.keys is None:
            self.keys, self.sums, self.mins, self.counts = keys, sums, mins, counts
            return
        allk = torch.cat([self.keys, keys])
        uniq, order, lengths = _segments(allk)
        self.sums = torch.segment_reduce(torch.cat([self.sums, sums])[order], "sum", lengths=lengths,
                                         axis=0, unsafe=True)
        self.mins = torch.segment_reduce(torch.cat([self.mins, mins])[order], "min", lengths=lengths,
                                         axis=0, unsafe=True)
        inv = torch.repeat_interleave(torch.arange(len(uniq), device=allk.device), lengths)
        cnt = torch.zeros(len(uniq), dtype=torch.long, device=allk.device)
        self.counts = cnt.index_add_(0, inv, torch.cat([self.counts, counts])[order])
        self.keys = uniq

    def result(self) -> Voxels:
        if self.feat_dim is None:
            raise ValueError("no points were added")
        out = self.out_dtype
        if self.keys is None:  # every chunk was empty
            def z(*shape, dtype=out):
                return torch.zeros(*shape, dtype=dtype, device=self.device)

            return Voxels(z(0, 3, dtype=torch.long), z(0, 3), z(0, 3), z(0, self.feat_dim), z(0), z(0),
                          z(0, dtype=torch.long), self.voxel_size, z(0) if self.has_fp else None)
        s = self.sums
        wsum = s[:, :1]
        k = 8 if self.has_fp else 7  # where the features start
        return Voxels(
            coords=decode_keys(self.keys),
            centers=(s[:, 1:4] / wsum).to(out),
            colors=(s[:, 4:7] / wsum).to(out),
            feats=(s[:, k:] / wsum).to(out),
            conf=self.mins.to(out),
            weight_sum=wsum[:, 0].to(out),
            counts=self.counts,
            voxel_size=self.voxel_size,
            footprint=(s[:, 7] / wsum[:, 0]).to(out) if self.has_fp else None,
        )


def _shape(x: object) -> str:
    return str(tuple(x.shape)) if isinstance(x, Tensor) else type(x).__name__


def voxelize(clouds: PointCloud | Iterable[PointCloud], voxel_size: float) -> Voxels:
    """Aggregate one point cloud (or a sequence of chunks) into voxels; see the module doc."""
    acc = VoxelAccumulator(voxel_size)
    for c in [clouds] if isinstance(clouds, PointCloud) else clouds:
        acc.add(c)
    return acc.result()


def lift_and_voxelize(
    depth: Tensor,
    conf: Tensor,
    images: Tensor,
    feats: Tensor,
    cameras: Cameras,
    voxel_size: float,
    *,
    chunk_views: int = 4,
    conf_percentile: float | None = None,
    mask: Tensor | None = None,
    weighting: str = "sigmoid",
) -> Voxels:
    """Lift ``chunk_views`` views at a time and stream them into voxels (shapes as :func:`lift_points`)."""
    if chunk_views < 1:
        raise ValueError(f"chunk_views must be >= 1, got {chunk_views}")
    acc = VoxelAccumulator(voxel_size)
    n = depth.shape[0]
    for s in range(0, n, chunk_views):
        e = min(n, s + chunk_views)
        acc.add(lift_points(depth[s:e], conf[s:e], images[s:e], feats[s:e], cameras[list(range(s, e))],
                            conf_percentile=conf_percentile, mask=None if mask is None else mask[s:e],
                            weighting=weighting))
    return acc.result()
