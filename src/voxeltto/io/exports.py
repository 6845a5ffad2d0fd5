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

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import InputError
from voxeltto.core.sh import sh_to_rgb

from . import colmap as colmap_io
from .glb import write_glb_gaussians
from .ply import write_ply
from .splat import write_splat

__all__ = ["EXPORT_FORMATS", "ExportFormat"]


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


EXPORT_FORMATS: dict[str, ExportFormat] = {
    "ply": ExportFormat(".ply", "scene_export.ply", "3DGS PLY", _ply),
    "splat": ExportFormat(".splat", "scene.splat", "the web viewers' 32-byte format", _splat),
    "colmap": ExportFormat(None, "colmap_export", "text model of the cameras, points from the Gaussian means",
                           _colmap),
    "glb-points": ExportFormat(".glb", "scene_points.glb", "coloured point cloud", _glb_points),
}
