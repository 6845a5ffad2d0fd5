"""COLMAP sparse models: text and binary read/write, conversion to our cameras, undistortion.

Formats as documented by COLMAP ("Output format" in its manual): ``cameras``, ``images`` and
``points3D`` as ``.txt`` or ``.bin`` (little-endian). COLMAP's conventions match ours: poses are
world-to-camera (qvec w,x,y,z and tvec), OpenCV axes, and the centre of the top-left pixel is
(0.5, 0.5). So K is taken from the parameters unchanged.

Camera models: every model is read and written; :func:`model_to_views` / :func:`colmap_K`
accept SIMPLE_PINHOLE and PINHOLE directly, undistort SIMPLE_RADIAL, RADIAL, OPENCV and
FULL_OPENCV images to a pinhole camera with the same K (``undistort=True``, the default) and
refuse the fisheye/FOV models with a ``ValueError``.

Modules: :mod:`.model` (the types), :mod:`.text` and :mod:`.binary` (the two formats),
:mod:`.convert` (to and from our cameras, undistortion); :func:`read_model` / :func:`write_model`
here pick the format.
"""

from __future__ import annotations

import struct
from pathlib import Path

from voxeltto.core.errors import InputError

from .binary import _read_cameras_bin, _read_images_bin, _read_points_bin, _write_binary
from .convert import (
    cameras_to_model,
    colmap_K,
    dist_coeffs,
    distort_normalized,
    model_to_cameras,
    undistort_image,
    undistort_normalized,
)
from .model import (
    CAMERA_MODELS,
    PINHOLE_MODELS,
    UNDISTORTABLE,
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    ColmapPoints,
    find_model_dir,
)
from .text import _read_cameras_txt, _read_images_txt, _read_points_txt, _write_text

__all__ = [
    "CAMERA_MODELS",
    "ColmapCamera",
    "ColmapImage",
    "ColmapPoints",
    "ColmapModel",
    "read_model",
    "write_model",
    "find_model_dir",
    "colmap_K",
    "dist_coeffs",
    "model_to_cameras",
    "cameras_to_model",
    "distort_normalized",
    "undistort_normalized",
    "undistort_image",
    "PINHOLE_MODELS",
    "UNDISTORTABLE",
]


def read_model(path: str | Path, *, points: bool = True) -> ColmapModel:
    """Read a COLMAP model from ``path`` (the model folder, or a scene folder with sparse/0).

    Binary files win when both exist. ``points=False`` skips points3D (large and not always needed).
    """
    d = find_model_dir(path)
    ext = ".bin" if (d / "cameras.bin").is_file() else ".txt"
    files = {k: d / f"{k}{ext}" for k in ("cameras", "images", "points3D")}
    if not files["images"].is_file():
        raise InputError(f"{d}: has cameras{ext} but no images{ext}")
    try:
        if ext == ".bin":
            cams, ims = _read_cameras_bin(files["cameras"]), _read_images_bin(files["images"])
            pts = (
                _read_points_bin(files["points3D"])
                if points and files["points3D"].is_file()
                else ColmapPoints.empty()
            )
        else:
            cams, ims = _read_cameras_txt(files["cameras"]), _read_images_txt(files["images"])
            pts = (
                _read_points_txt(files["points3D"])
                if points and files["points3D"].is_file()
                else ColmapPoints.empty()
            )
    except (struct.error, OverflowError, MemoryError) as e:
        raise InputError(f"{d}: corrupt COLMAP model ({type(e).__name__}: {e})") from e
    model = ColmapModel(cams, ims, pts)
    model.validate(str(d))
    return model


def write_model(model: ColmapModel, path: str | Path, *, binary: bool = True) -> None:
    """Write ``model`` into folder ``path`` as .bin (default) or .txt files (each file atomic)."""
    d = Path(path)
    d.mkdir(parents=True, exist_ok=True)
    model.validate("model to write")
    if binary:
        _write_binary(model, d)
    else:
        _write_text(model, d)
