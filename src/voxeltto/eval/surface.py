"""The DTU surface metric of ``voxeltto eval``: rendered depth fused into a cloud, DTU Chamfer in mm.

For every protocol (input / test views) of a DTU scene the rendered depth of that protocol's views
(V: median depth; R: normalised expected depth) is back-projected with the *given* cameras and
fused into one cloud (:func:`fuse_rendered_depth`): a pixel enters when its rendered alpha is at
least ``min_alpha`` (0.5; for V this is the median depth's own validity condition, T(inf) < 1/2)
and, when the dataset has object masks, when it lies on the object. The cloud is mapped from the
reader's frame to DTU's world in millimetres (:func:`to_dtu_world`: ``scale_mat`` when the reader
normalised the cameras, nothing otherwise) and scored by
:func:`voxeltto.metrics.chamfer.dtu_chamfer` (0.2 mm thinning, ObsMask, ground plane, 20 mm
cap) against the scan's STL points: accuracy, completeness, overall (mm).

Rendered depth arrives in the given cameras' units: after TTO the scene is in that frame; without
TTO the runner has mapped it with the Umeyama Sim(3) of the context cameras (depth times its scale).

The evaluation data (``SampleSet`` + ``Points`` of DTU MVS 2014) is looked up with
:func:`find_dtu_eval_root`: ``--dtu-eval-root`` when given, else the dataset root and its parent
(each as the "MVS Data" folder, or holding ``MVS Data/`` or ``SampleSet/MVS Data/``). Absent data
gives ``None`` metrics with the reason (shown as n/a, never 0).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from voxeltto.core import Cameras
from voxeltto.core.config import Config
from voxeltto.core.errors import ConfigError, InputError
from voxeltto.data.datasets.dtu import DTUEvaluation
from voxeltto.metrics.chamfer import depth_to_points, dtu_chamfer, load_dtu_mask

__all__ = [
    "SURFACE_KEYS",
    "SurfaceConfig",
    "DTUSurface",
    "SurfaceUnavailable",
    "dtu_scan_id",
    "find_dtu_eval_root",
    "fuse_rendered_depth",
    "to_dtu_world",
    "dtu_surface_for_scene",
]

# accuracy / completeness / overall (mm) as row keys of the result tables
SURFACE_KEYS = ("chamfer_acc", "chamfer_comp", "chamfer_overall")


@dataclass
class SurfaceConfig(Config):
    """min_alpha: rendered alpha a pixel needs to be fused; stride: fuse every stride-th pixel
    (1 = all); use_masks: apply the dataset's object masks; downsample / patch / max_dist: the
    official protocol's thinning radius, box margin and outlier cap (mm)."""

    min_alpha: float = 0.5
    """Rendered alpha a pixel needs (>=) to be fused, in [0, 1] (0.5: V's median-depth validity)."""
    stride: int = 1
    """Fuse every stride-th pixel along each image axis (1: all)."""
    use_masks: bool = True
    """Fuse only the pixels on the dataset's object masks, when it has them."""
    downsample: float = 0.2
    """Thinning radius (mm) of the fused cloud before scoring: kept points are this far apart (<= 0: none)."""
    patch: float = 60.0
    """Box margin (mm): predicted points outside [bb_min - patch, bb_max + 2 patch) of the ObsMask box go."""
    max_dist: float = 20.0
    """Outlier cap: nearest distances of this or more are left out of the accuracy and completeness (mm)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_alpha <= 1.0:
            raise ConfigError(f"surface min_alpha must be in [0, 1], got {self.min_alpha}")
        if self.stride < 1:
            raise ConfigError(f"surface stride must be >= 1, got {self.stride}")


def dtu_scan_id(scene: str) -> int:
    """The DTU scan number of a scene folder name (``dtu_scan24`` / ``scan24`` -> 24)."""
    m = re.search(r"(\d+)\D*$", scene)
    if m is None:
        raise InputError(f"dtu: scene name {scene!r} holds no scan number (expected e.g. dtu_scan24)")
    return int(m.group(1))


def find_dtu_eval_root(dataset_root: str | Path, explicit: str | Path | None = None) -> Path:
    """The "MVS Data" folder of the DTU evaluation data (see the module docstring). Raises
    ``ValueError`` saying where it looked when there is none."""

    cands = [Path(explicit)] if explicit is not None else [Path(dataset_root), Path(dataset_root).parent]
    for c in cands:
        try:
            return DTUEvaluation(c).root
        except ValueError:
            continue
    where = ", ".join(str(c) for c in cands)
    hint = "" if explicit is not None else "; pass --dtu-eval-root"
    raise InputError(f"no DTU evaluation data (ObsMask/, Points/stl/) under {where}{hint}")


def fuse_rendered_depth(
    depth: Tensor,
    alpha: Tensor,
    cameras: Cameras,
    masks: Tensor | None = None,
    *,
    min_alpha: float = 0.5,
    stride: int = 1,
) -> Tensor:
    """(P, 3) float64 world points of the rendered depth of N views.

    depth: (N, H, W) camera z (0 = no depth); alpha: (N, H, W) rendered alpha; cameras: the N
    cameras the depth was rendered at; masks: optional (N, H, W) bool (True = fuse).
    """

    n, h, w = depth.shape
    if alpha.shape != depth.shape:
        raise ValueError(f"fuse: alpha {tuple(alpha.shape)} and depth {tuple(depth.shape)} differ in shape")
    if len(cameras) != n or (cameras.height, cameras.width) != (h, w):
        raise ValueError(
            f"fuse: {len(cameras)} cameras of {cameras.height}x{cameras.width} for {n} depth maps of {h}x{w}"
        )
    keep = alpha.cpu() >= min_alpha
    if masks is not None:
        if masks.shape != depth.shape:
            raise ValueError(f"fuse: masks {tuple(masks.shape)} and depth {tuple(depth.shape)} differ")
        keep &= masks.cpu().bool()
    if stride > 1:
        sub = torch.zeros_like(keep)
        sub[:, ::stride, ::stride] = True
        keep &= sub
    pts, _ = depth_to_points(depth.cpu().double(), cameras.K.cpu().double(), cameras.w2c.cpu().double(), keep)
    return pts


def to_dtu_world(points: Tensor | np.ndarray, meta: dict) -> np.ndarray:
    """(P, 3) points of a DTU reader's frame -> DTU world (mm): ``x_world = scale_mat @ [x, 1]``
    when the reader normalised the cameras (``meta["normalized"]``), unchanged otherwise."""
    p = (
        points.detach().cpu().double().numpy()
        if isinstance(points, Tensor)
        else np.asarray(points, np.float64)
    )
    if not meta.get("normalized", False):
        return p
    if "scale_mat" not in meta:
        raise InputError("dtu: normalised views without meta['scale_mat']; cannot map them to mm")
    sm = np.asarray(meta["scale_mat"], dtype=np.float64)
    if sm.shape != (4, 4):
        raise InputError(f"dtu: scale_mat must be 4x4, got {sm.shape}")
    return p @ sm[:3, :3].T + sm[:3, 3]


class SurfaceUnavailable:
    """The surface metric of a scene that cannot have one: ``None`` metrics with the reason."""

    def __init__(self, reason: str) -> None:
        self.reason = reason

    def info(self) -> dict:
        return {"available": False, "reason": self.reason}

    def __call__(self, depth: Tensor, alpha: Tensor, views) -> dict:
        return {**{k: None for k in SURFACE_KEYS}, **self.info()}


class DTUSurface:
    """One DTU scan's evaluation data; called with a protocol's rendered depth it returns the
    Chamfer metrics (see the module docstring).

    gt_points: (G, 3) STL points (mm); mask: the scan's :class:`~voxeltto.metrics.chamfer.DTUMask`.
    """

    def __init__(
        self,
        gt_points: np.ndarray,
        mask,
        scan: int,
        eval_root: Path | None = None,
        cfg: SurfaceConfig | None = None,
    ) -> None:
        self.gt_points = np.asarray(gt_points, dtype=np.float64)
        self.mask = mask
        self.scan = int(scan)
        self.eval_root = eval_root
        self.cfg = cfg or SurfaceConfig()

    @classmethod
    def load(cls, eval_root: str | Path, scan: int, cfg: SurfaceConfig | None = None) -> DTUSurface:

        ev = DTUEvaluation(eval_root)
        data = ev.load(scan)  # STL points (and a check of every file)
        return cls(data["points"], load_dtu_mask(ev.root, scan), scan, ev.root, cfg)

    def info(self) -> dict:
        return {
            "available": True,
            "reason": None,
            "scan": self.scan,
            "eval_root": None if self.eval_root is None else str(self.eval_root),
            "config": self.cfg.to_dict(),
        }

    def __call__(self, depth: Tensor, alpha: Tensor, views) -> dict:

        cfg = self.cfg
        masks = views.masks if cfg.use_masks else None
        pts = fuse_rendered_depth(
            depth, alpha, views.cameras, masks, min_alpha=cfg.min_alpha, stride=cfg.stride
        )
        out: dict[str, Any] = {"available": True, "reason": None, "masked": masks is not None}
        if len(pts) == 0:
            return {
                **out,
                **{k: None for k in SURFACE_KEYS},
                "available": False,
                "reason": f"no rendered pixel has alpha >= {cfg.min_alpha}",
                "n_fused": 0,
            }
        world = to_dtu_world(pts, views.meta)
        try:
            r = dtu_chamfer(
                world,
                self.gt_points,
                self.mask,
                downsample=cfg.downsample,
                patch=cfg.patch,
                max_dist=cfg.max_dist,
            )
        except ValueError as e:  # e.g. nothing in the scan's box: say so instead of failing the run
            return {
                **out,
                **{k: None for k in SURFACE_KEYS},
                "available": False,
                "reason": str(e),
                "n_fused": int(len(world)),
            }
        out.update(chamfer_acc=r["accuracy"], chamfer_comp=r["completeness"], chamfer_overall=r["overall"])
        out.update({k: v for k, v in r.items() if k.startswith("n_")})
        out["n_fused"] = int(len(world))
        return out


def dtu_surface_for_scene(
    eval_root: Path | str | None, root_error: str | None, scene: str, cfg: SurfaceConfig | None = None
) -> DTUSurface | SurfaceUnavailable:
    """The scene's :class:`DTUSurface`, or :class:`SurfaceUnavailable` with the reason (no
    evaluation root: ``root_error``; files of the scan missing or malformed)."""
    if eval_root is None:
        return SurfaceUnavailable(root_error or "no DTU evaluation data")
    try:
        scan = dtu_scan_id(scene)
        return DTUSurface.load(eval_root, scan, cfg)
    except (ValueError, FileNotFoundError) as e:
        return SurfaceUnavailable(str(e))
