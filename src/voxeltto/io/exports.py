"""The registry of scene export formats (``voxeltto export --format NAME``).

A format is one :class:`ExportFormat`: its file suffix (``None``: it writes a folder), the default
name inside the scene folder, a one-line description and ``write(path, gaussians, cameras, names)``.
Adding a format is one entry in :data:`EXPORT_FORMATS`; the CLI's choices, help and defaults come
from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import InputError
from voxeltto.core.sh import sh_to_rgb

from . import colmap as colmap_io
from .compressed_ply import write_compressed_ply
from .glb import write_glb_gaussians
from .ply import write_ply
from .splat import write_splat
from .spz import write_spz

__all__ = ["EXPORT_FORMATS", "ExportFilter", "ExportFormat"]


@dataclass(frozen=True)
class ExportFormat:
    """How one format is written. ``write`` gets a path to create: a file with ``suffix``, or for
    ``suffix=None`` an empty folder (the caller stages and swaps it in)."""

    suffix: str | None
    default_name: str
    description: str
    write: Callable[[Path, Gaussians, Cameras | None, list[str]], None]


def _ply(path: Path, g: Gaussians, cams: Cameras | None, names: list[str]) -> None:
    write_ply(path, g)


def _splat(path: Path, g: Gaussians, cams: Cameras | None, names: list[str]) -> None:
    write_splat(path, g)


def _spz(path: Path, g: Gaussians, cams: Cameras | None, names: list[str]) -> None:
    write_spz(path, g)


def _compressed_ply(path: Path, g: Gaussians, cams: Cameras | None, names: list[str]) -> None:
    write_compressed_ply(path, g)


def _glb_points(path: Path, g: Gaussians, cams: Cameras | None, names: list[str]) -> None:
    write_glb_gaussians(path, g, min_opacity=1.0 / 255.0)


def _colmap(folder: Path, g: Gaussians, cams: Cameras | None, names: list[str]) -> None:
    """Text model of the cameras; points = the means of the Gaussians with opacity > 0.5 (their
    DC colour), with empty tracks."""
    if cams is None:
        raise InputError(f"{folder}: the scene has no cameras.json, nothing to export as COLMAP")
    keep = g.opacities > 0.5
    pts = colmap_io.ColmapPoints.empty()
    if bool(keep.any()):
        xyz = g.means[keep].double().numpy()
        rgb = (sh_to_rgb(g.sh[keep, 0]).clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        n = len(xyz)
        pts = colmap_io.ColmapPoints(np.arange(1, n + 1, dtype=np.int64), xyz, rgb, np.zeros(n),
                                     [np.zeros((0, 2), np.int64) for _ in range(n)])
    model = colmap_io.cameras_to_model(cams.to(dtype=torch.float64), names, points=pts)
    colmap_io.write_model(model, folder, binary=False)


@dataclass(frozen=True)
class ExportFilter:
    """Which Gaussians go into an export, applied in this order (each a no-op when None):

    * ``crop``: keep the means inside the axis-aligned box (x0, y0, z0, x1, y1, z1), in the
      scene's frame (the user's when reconstruct was given cameras);
    * ``min_opacity``: keep opacity >= this;
    * ``conf_percentile``: drop the Gaussians whose voxel confidence is below the P-th percentile of
      the scene's (``confidence``: the per-Gaussian values a scene stores in its PLY);
    * ``max_gaussians``: keep the N largest by opacity x volume (the product of the three scales),
      ties broken by index."""

    min_opacity: float | None = None
    conf_percentile: float | None = None
    max_gaussians: int | None = None
    crop: tuple[float, float, float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.min_opacity is not None and not 0.0 <= self.min_opacity <= 1.0:
            raise InputError(f"min_opacity must be in [0, 1], got {self.min_opacity}", param="min_opacity")
        if self.conf_percentile is not None and not 0.0 <= self.conf_percentile < 100.0:
            raise InputError(f"conf_percentile must be in [0, 100), got {self.conf_percentile}",
                             param="conf_percentile")
        if self.max_gaussians is not None and self.max_gaussians < 1:
            raise InputError(f"max_gaussians must be >= 1, got {self.max_gaussians}", param="max_gaussians")
        if self.crop is not None:
            c = self.crop
            if len(c) != 6 or not all(np.isfinite(c)) or not all(c[i] < c[i + 3] for i in range(3)):
                raise InputError(f"crop must be six numbers x0,y0,z0,x1,y1,z1 with x0 < x1, y0 < y1, "
                                 f"z0 < z1, got {','.join(map(str, c))}", param="crop")

    @property
    def active(self) -> bool:
        return any(v is not None for v in (self.min_opacity, self.conf_percentile, self.max_gaussians,
                                           self.crop))

    def apply(self, g: Gaussians, confidence: Tensor | None = None
              ) -> tuple[Gaussians, list[tuple[str, int]]]:
        """(the kept Gaussians, [(step, count after it)] starting with ("all", N))."""
        keep = torch.ones(len(g), dtype=torch.bool)
        counts = [("all", len(g))]
        if self.crop is not None:
            lo = torch.tensor(self.crop[:3], dtype=g.means.dtype)
            hi = torch.tensor(self.crop[3:], dtype=g.means.dtype)
            keep &= ((g.means >= lo) & (g.means <= hi)).all(-1)
            counts.append(("crop", int(keep.sum())))
        if self.min_opacity is not None:
            keep &= g.opacities >= self.min_opacity
            counts.append(("min_opacity", int(keep.sum())))
        if self.conf_percentile is not None:
            if confidence is None:
                raise InputError("the scene stores no per-Gaussian confidence (its scene.ply has no "
                                 "'confidence' property: written by another tool, or before voxeltto kept "
                                 "it); reconstruct it again, or leave out conf_percentile",
                                 param="conf_percentile")
            cut = float(np.percentile(confidence.double().numpy(), self.conf_percentile))
            keep &= confidence >= cut
            counts.append(("conf_percentile", int(keep.sum())))
        if self.max_gaussians is not None and int(keep.sum()) > self.max_gaussians:
            score = g.opacities.double() * g.scales.double().prod(-1)
            score = torch.where(keep, score, torch.full_like(score, -1.0))
            top = torch.sort(score, descending=True, stable=True).indices[: self.max_gaussians]
            chosen = torch.zeros_like(keep)
            chosen[top] = True
            keep &= chosen
            counts.append(("max_gaussians", int(keep.sum())))
        return g.select(keep), counts


EXPORT_FORMATS: dict[str, ExportFormat] = {
    "ply": ExportFormat(".ply", "scene_export.ply", "3DGS PLY", _ply),
    "splat": ExportFormat(".splat", "scene.splat", "the web viewers' 32-byte format", _splat),
    "spz": ExportFormat(".spz", "scene.spz", "Niantic's compressed SPZ, version 3", _spz),
    "compressed-ply": ExportFormat(".compressed.ply", "scene.compressed.ply",
                                   "PlayCanvas's chunked, quantised PLY (SuperSplat)", _compressed_ply),
    "colmap": ExportFormat(None, "colmap_export", "text model of the cameras, points from the Gaussian means",
                           _colmap),
    "glb-points": ExportFormat(".glb", "scene_points.glb", "coloured point cloud", _glb_points),
}
