"""Point-cloud Chamfer distances, including DTU's official evaluation protocol.

The DTU protocol (DTU MVS 2014's MATLAB evaluation as ported by DTUeval-python and used by
2DGS / DA3), all lengths in millimetres in DTU's world frame:

1. the prediction is shuffled and thinned so no two kept points are closer than 0.2 mm
   (greedy, in the shuffled order);
2. points outside the scan's bounding box widened by ``patch`` (60 mm below, 120 mm above) are
   dropped;
3. **accuracy**: prediction -> ground-truth (STL) nearest distances over the predicted points that
   fall in an observed cell of ``ObsMask`` (voxel grid with corner ``BB[0]`` and cell ``Res``), mean
   of the distances below ``max_dist`` (20 mm);
4. **completeness**: ground-truth points above the ground plane ``P`` (``P . [x, 1] > 0``) ->
   in-box prediction distances, mean of those below ``max_dist``;
5. **overall** = (accuracy + completeness) / 2.

Nearest neighbours use :class:`scipy.spatial.cKDTree`. Inputs are (P, 3) float numpy arrays or
tensors (converted to float64 numpy).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from voxeltto.core.geometry import backproject_depth

__all__ = ["DTUMask", "chamfer_distance", "dtu_chamfer", "load_dtu_mask", "nearest_distances",
           "radius_downsample", "depth_to_points"]


def _points(name: str, x) -> np.ndarray:
    a = x.detach().cpu().double().numpy() if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be a (P, 3) point array, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains {int((~np.isfinite(a)).any(axis=1).sum())} non-finite point(s)")
    return a


def nearest_distances(query, ref) -> np.ndarray:
    """(Q,) distance from every ``query`` point to its nearest ``ref`` point (KD-tree)."""
    from scipy.spatial import cKDTree

    q = _points("query points", query)
    r = _points("reference points", ref)
    if len(r) == 0:
        raise ValueError("nearest distances: the reference point cloud is empty")
    if len(q) == 0:
        return np.zeros(0)
    d, _ = cKDTree(r).query(q, k=1, workers=-1)
    return d


def _capped_mean(d: np.ndarray, max_dist: float | None) -> float:
    if max_dist is not None:
        d = d[d < max_dist]
    return float(d.mean()) if len(d) else float("nan")


def chamfer_distance(pred, gt, *, max_dist: float | None = None) -> dict:
    """Symmetric Chamfer of two (P, 3) clouds: ``accuracy`` (pred -> gt mean nearest distance),
    ``completeness`` (gt -> pred) and ``overall`` (their mean). With ``max_dist`` only distances
    below it are averaged (the DTU cap)."""
    acc = _capped_mean(nearest_distances(pred, gt), max_dist)
    comp = _capped_mean(nearest_distances(gt, pred), max_dist)
    return {"accuracy": acc, "completeness": comp, "overall": (acc + comp) / 2}


def radius_downsample(points, radius: float, *, seed: int | None = 0) -> np.ndarray:
    """Greedy thinning: shuffle (``seed``; None = unseeded as the official script), then keep a point
    and drop every later point within ``radius`` of it. Returns the kept (K, 3) points; any two
    are at least ``radius`` apart."""
    from scipy.spatial import cKDTree

    p = _points("points", points).copy()
    if radius <= 0 or len(p) == 0:
        return p
    np.random.default_rng(seed).shuffle(p, axis=0)
    n = len(p)
    # A point survives iff no earlier survivor lies within the radius, so only the "later"
    # neighbour j > i of each pair matters: CSR of those, walked once in order.
    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray")
    pairs = pairs[np.argsort(pairs[:, 0], kind="stable")]
    later = pairs[:, 1]
    off = np.searchsorted(pairs[:, 0], np.arange(n + 1))
    keep = np.ones(n, dtype=bool)
    for i in np.flatnonzero(off[1:] > off[:-1]).tolist():
        if keep[i]:
            keep[later[off[i]:off[i + 1]]] = False
    return p[keep]


@dataclass
class DTUMask:
    """A DTU scan's observation mask and ground plane.

    obs_mask: (X, Y, Z) bool voxel grid; bb: (2, 3) bounding-box min and max (mm); res: cell size
    (mm); plane: (4,) ground plane ``P`` with ``P . [x, y, z, 1] > 0`` above the table.
    """

    obs_mask: np.ndarray
    bb: np.ndarray
    res: float
    plane: np.ndarray

    def __post_init__(self) -> None:
        self.obs_mask = np.asarray(self.obs_mask).astype(bool)
        self.bb = np.asarray(self.bb, dtype=np.float64).reshape(-1)
        if self.obs_mask.ndim != 3:
            raise ValueError(f"ObsMask must be a 3D voxel grid, got shape {self.obs_mask.shape}")
        if self.bb.size != 6:
            raise ValueError(f"BB must hold 2 x 3 numbers (min, max), got {self.bb.size}")
        self.bb = self.bb.reshape(2, 3)
        self.res = float(np.asarray(self.res).reshape(-1)[0])
        if not self.res > 0:
            raise ValueError(f"ObsMask resolution must be positive, got {self.res}")
        self.plane = np.asarray(self.plane, dtype=np.float64).reshape(-1)
        if self.plane.size != 4:
            raise ValueError(f"ground plane must have 4 coefficients, got {self.plane.size}")


def load_dtu_mask(root: str | Path, scan: int) -> DTUMask:
    """Read ``root/ObsMask/ObsMask{scan}_10.mat`` and ``root/ObsMask/Plane{scan}.mat`` (DTU's layout)."""
    from scipy.io import loadmat

    root = Path(root)
    obs_file = root / "ObsMask" / f"ObsMask{scan}_10.mat"
    plane_file = root / "ObsMask" / f"Plane{scan}.mat"
    for f in (obs_file, plane_file):
        if not f.is_file():
            raise FileNotFoundError(
                f"DTU evaluation file {f} is missing; download 'SampleSet' / 'Points' from the DTU MVS "
                "2014 page and point root at the folder holding ObsMask/")
    m = loadmat(str(obs_file))
    for k in ("ObsMask", "BB", "Res"):
        if k not in m:
            raise ValueError(f"{obs_file} has no '{k}' entry")
    # the official script casts BB to float32 before gridding; so do we, for identical cells
    bb = np.asarray(m["BB"]).astype(np.float32).astype(np.float64)
    return DTUMask(m["ObsMask"], bb, m["Res"], loadmat(str(plane_file))["P"])


def dtu_chamfer(pred, gt, mask: DTUMask, *, downsample: float = 0.2, patch: float = 60.0,
                max_dist: float = 20.0, seed: int | None = 0) -> dict:
    """DTU accuracy / completeness / overall (mm) of a predicted cloud against the STL cloud.

    pred: (P, 3) fused prediction; gt: (G, 3) ``stl{scan:03}_total.ply`` points; mask: the scan's
    :class:`DTUMask`. Returns also the point counts used at each step.
    """
    data = radius_downsample(pred, downsample, seed=seed)
    stl = _points("ground-truth points", gt)
    bb = mask.bb
    inbound = ((data >= bb[0] - patch) & (data < bb[1] + 2 * patch)).all(axis=1)
    data_in = data[inbound]
    if len(data_in) == 0:
        raise ValueError("DTU Chamfer: no predicted point lies in the scan's bounding box "
                         "(wrong frame or units?)")
    grid = np.around((data_in - bb[0]) / mask.res).astype(np.int64)
    shape = np.array(mask.obs_mask.shape)
    grid_in = ((grid >= 0) & (grid < shape)).all(axis=1)
    in_obs = np.zeros(len(data_in), dtype=bool)
    g = grid[grid_in]
    in_obs[np.flatnonzero(grid_in)] = mask.obs_mask[g[:, 0], g[:, 1], g[:, 2]]
    data_obs = data_in[in_obs]
    above = stl @ mask.plane[:3] + mask.plane[3] > 0
    stl_above = stl[above]
    acc = _capped_mean(nearest_distances(data_obs, stl), max_dist) if len(data_obs) else float("nan")
    comp = _capped_mean(nearest_distances(stl_above, data_in), max_dist) if len(stl_above) else float("nan")
    return {
        "accuracy": acc,
        "completeness": comp,
        "overall": (acc + comp) / 2,
        "n_pred": int(len(_points("predicted points", pred))),
        "n_downsampled": int(len(data)),
        "n_in_box": int(len(data_in)),
        "n_observed": int(len(data_obs)),
        "n_gt_above_plane": int(len(stl_above)),
    }


def depth_to_points(depth: Tensor, K: Tensor, w2c: Tensor, mask: Tensor | None = None,
                    colors: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """Fuse depth maps into one world point cloud (no consistency filtering).

    depth: (N, H, W) camera z; K: (N, 3, 3); w2c: (N, 4, 4); mask: optional (N, H, W) bool (pixels
    with depth <= 0 or non-finite are always dropped); colors: optional (N, 3, H, W).
    Returns points (P, 3) and colours (P, 3) (or None).
    """

    pts = backproject_depth(depth, K, w2c)
    keep = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        keep &= mask.bool()
    cols = colors.permute(0, 2, 3, 1)[keep] if colors is not None else None
    return pts[keep], cols
