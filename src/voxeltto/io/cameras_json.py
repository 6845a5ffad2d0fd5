"""``cameras.json``: VoxelTTO's own camera file (our conventions, nothing converted).

::

    {
      "format": "voxeltto-cameras", "version": 1,
      "convention": "opencv-w2c",          # OpenCV axes, world-to-camera, pixel K, centres at +0.5
      "frames": [
        {"file_path": "images/000.png", "width": 640, "height": 480,
         "w2c": [[r00, r01, r02, t0], [r10, r11, r12, t1], [r20, r21, r22, t2], [0, 0, 0, 1]],
         "K": [[fx, s, cx], [0, fy, cy], [0, 0, 1]]},
        ...
      ]
    }

``file_path`` is relative to the JSON file's folder (or absolute). Reading validates everything
and names the file, frame and field of the first problem: rigid ``w2c`` (orthonormal rotation with
det +1 to 1e-4, last row 0 0 0 1), a pinhole ``K`` (positive focal lengths, last row 0 0 1), a
positive integer size, unique file names. Values round-trip exactly (JSON floats are float64).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from voxeltto.core.errors import InputError

from ..core.cameras import Cameras
from .atomic import atomic_write_text
from .jsonfile import read_json

__all__ = ["CameraView", "CamerasFile", "read_cameras_json", "read_camera_views", "write_cameras_json",
           "FORMAT_NAME", "FORMAT_VERSION"]

FORMAT_NAME = "voxeltto-cameras"
FORMAT_VERSION = 1
_ROT_TOL = 1e-4


@dataclass
class CameraView:
    """One entry of a cameras.json: w2c (4, 4), K (3, 3) float64, size and file name."""

    w2c: torch.Tensor
    K: torch.Tensor
    width: int
    height: int
    file_path: str


@dataclass
class CamerasFile:
    """A cameras.json whose views share one image size: ``cameras`` and per-view ``file_paths``
    (as written); ``root`` is the JSON file's folder."""

    cameras: Cameras
    file_paths: list[str]
    root: Path

    def resolve(self) -> list[Path]:
        """The image paths, relative ones resolved against :attr:`root`."""
        return [Path(p) if Path(p).is_absolute() else self.root / p for p in self.file_paths]


def _matrix(where: str, name: str, value, rows: int, cols: int) -> torch.Tensor:
    ok = isinstance(value, list) and len(value) == rows and all(
        isinstance(r, list) and len(r) == cols for r in value)
    if not ok:
        raise InputError(f"{where}: '{name}' must be a {rows}x{cols} list of lists of numbers")
    flat = [x for r in value for x in r]
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in flat):
        raise InputError(f"{where}: '{name}' holds a non-number")
    if not all(math.isfinite(x) for x in flat):
        raise InputError(f"{where}: '{name}' holds NaN or infinity")
    return torch.tensor(value, dtype=torch.float64)


def _check_w2c(where: str, w2c: torch.Tensor) -> None:
    if not torch.allclose(w2c[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=w2c.dtype), atol=1e-9):
        raise InputError(f"{where}: 'w2c' last row must be [0, 0, 0, 1], got {w2c[3].tolist()}")
    R = w2c[:3, :3]
    err = float((R @ R.T - torch.eye(3, dtype=R.dtype)).abs().max())
    if err > _ROT_TOL:
        raise InputError(f"{where}: 'w2c' rotation is not orthonormal (max |R R^T - I| = {err:.2e}); "
                         "scale or shear in the pose? write a rigid world-to-camera matrix")
    if float(torch.det(R)) < 0:
        raise InputError(f"{where}: 'w2c' rotation has determinant -1 (a reflection); check the axis "
                         "convention (OpenCV: x right, y down, z forward)")


def _check_K(where: str, K: torch.Tensor) -> None:
    if K[2].tolist() != [0.0, 0.0, 1.0] or float(K[1, 0]) != 0.0:
        raise InputError(f"{where}: 'K' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if not (float(K[0, 0]) > 0 and float(K[1, 1]) > 0):
        raise InputError(f"{where}: 'K' focal lengths must be positive, got fx={float(K[0, 0])} "
                         f"fy={float(K[1, 1])}")


def _parse(doc, source: str) -> list[CameraView]:
    if not isinstance(doc, dict):
        raise InputError(f"{source}: the top level must be a JSON object with a 'frames' list")
    frames = doc.get("frames")
    if isinstance(frames, list) and frames and isinstance(frames[0], dict) and \
            "transform_matrix" in frames[0]:
        raise InputError(f"{source} looks like a nerfstudio / instant-ngp transforms.json (OpenGL "
                         "camera-to-world 'transform_matrix'); pass it as a transforms.json, "
                         "not a cameras.json")
    if doc.get("format", FORMAT_NAME) != FORMAT_NAME:
        raise InputError(f"{source}: 'format' is {doc.get('format')!r}, expected {FORMAT_NAME!r}")
    version = doc.get("version", FORMAT_VERSION)
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise InputError(f"{source}: 'version' must be a whole number >= 1 (this reader writes "
                         f"{FORMAT_VERSION}), got {version!r}")
    if version > FORMAT_VERSION:
        raise InputError(f"{source}: cameras.json version {version} is newer than this reader "
                         f"({FORMAT_VERSION}); upgrade voxeltto")
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{source}: 'frames' must be a non-empty list")
    views = []
    seen: dict[str, int] = {}
    for i, fr in enumerate(frames):
        where = f"{source}, frame {i}"
        if not isinstance(fr, dict):
            raise InputError(f"{where}: each frame must be a JSON object")
        missing = [k for k in ("file_path", "width", "height", "w2c", "K") if k not in fr]
        if missing:
            hint = " (found 'c2w': this format stores world-to-camera 'w2c')" if "c2w" in fr else ""
            raise InputError(f"{where}: missing {missing}{hint}")
        fp = fr["file_path"]
        if not isinstance(fp, str) or not fp:
            raise InputError(f"{where}: 'file_path' must be a non-empty string")
        if fp in seen:
            raise InputError(f"{where}: file_path {fp!r} repeats frame {seen[fp]}")
        seen[fp] = i
        size = {}
        for k in ("width", "height"):
            v = fr[k]
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise InputError(f"{where}: '{k}' must be a positive integer, got {fr[k]!r}")
            size[k] = v
        w2c = _matrix(where, "w2c", fr["w2c"], 4, 4)
        _check_w2c(where, w2c)
        K = _matrix(where, "K", fr["K"], 3, 3)
        _check_K(where, K)
        views.append(CameraView(w2c, K, size["width"], size["height"], fp))
    return views


def read_camera_views(path: str | Path) -> list[CameraView]:
    """Every view of a cameras.json (sizes may differ), validated."""
    path = Path(path)
    return _parse(read_json(path, "cameras file"), str(path))


def read_cameras_json(path: str | Path, *, dtype: torch.dtype = torch.float32) -> CamerasFile:
    """Read a cameras.json whose views share one image size into :class:`Cameras`."""
    path = Path(path)
    views = read_camera_views(path)
    sizes = sorted({(v.height, v.width) for v in views})
    if len(sizes) > 1:
        raise InputError(f"{path}: views have different image sizes {sizes}; Cameras needs one size per set "
                         "(use read_camera_views and group them)")
    cams = Cameras(torch.stack([v.w2c for v in views]).to(dtype), torch.stack([v.K for v in views]).to(dtype),
                   views[0].height, views[0].width)
    return CamerasFile(cams, [v.file_path for v in views], path.parent)


def write_cameras_json(path: str | Path, cameras: Cameras, file_paths: list[str], *,
                       extra: dict | None = None) -> Path:
    """Write ``cameras`` with one ``file_paths`` entry per view, atomically; ``extra`` adds top-level
    keys (e.g. provenance). The same validation as reading runs first, so what is written reads back."""
    path = Path(path)
    if len(file_paths) != len(cameras):
        raise ValueError(f"{len(cameras)} cameras but {len(file_paths)} file paths")
    w2c = cameras.w2c.detach().cpu().double()
    K = cameras.K.detach().cpu().double()
    frames = [
        {"file_path": str(fp), "width": cameras.width, "height": cameras.height,
         "w2c": w2c[i].tolist(), "K": K[i].tolist()}
        for i, fp in enumerate(file_paths)
    ]
    doc = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "convention": "opencv-w2c"}
    for k, v in (extra or {}).items():
        if k in ("format", "version", "convention", "frames"):
            raise ValueError(f"extra key {k!r} is reserved")
        doc[k] = v
    doc["frames"] = frames
    try:
        _parse(doc, str(path))
    except InputError as e:  # cameras we were given to write are not valid: the caller's bug
        raise ValueError(f"cannot write {e}") from e
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
    return path
