"""nerfstudio / instant-ngp ``transforms.json``: read, validate, write.

Format (docs.nerf.studio, "Data conventions"): intrinsics ``fl_x, fl_y, cx, cy, w, h`` and
distortion ``k1..k4, p1, p2`` at the top level or per frame (per frame wins);
``camera_model`` PINHOLE / OPENCV / OPENCV_FISHEYE / EQUIRECTANGULAR; ``frames`` with
``file_path`` (relative to the JSON's folder), ``transform_matrix`` = camera-to-world in
OpenGL axes (x right, y up, z back), optional ``depth_file_path`` / ``mask_path``. Blender-NeRF
files with only ``camera_angle_x`` are accepted (focal from the image width). nerfstudio puts
pixel centres at +0.5 like we do, so K is used unchanged; poses convert at this edge only.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from voxeltto.core import Cameras
from voxeltto.core.cameras import OPENGL_TO_OPENCV
from voxeltto.core.errors import InputError

from .atomic import atomic_write_text
from .jsonfile import read_json
from .poses import rigid_pose_4x4

__all__ = ["NerfstudioFrame", "read_transforms", "parse_transforms", "write_transforms", "frames_to_cameras"]

_DIST_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_MODELS = ("PINHOLE", "OPENCV", "SIMPLE_PINHOLE")
_REFUSED = ("OPENCV_FISHEYE", "EQUIRECTANGULAR", "FISHEYE624")


@dataclass
class NerfstudioFrame:
    """One frame: image path, OpenCV c2w (4, 4) float64, intrinsics and distortion."""

    file_path: Path
    c2w: np.ndarray
    fx: float | None
    fy: float | None
    cx: float | None
    cy: float | None
    w: int | None
    h: int | None
    camera_angle_x: float | None
    dist: dict[str, float]
    camera_model: str
    depth_path: Path | None = None
    mask_path: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    rel_path: str = ""  # file_path as written in the JSON


def _finite_number(v: Any, key: str, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InputError(f"{where}: '{key}' must be a number, got {v!r}")
    if not math.isfinite(float(v)):
        raise InputError(f"{where}: '{key}' is not finite")
    return float(v)


def _matrix(v: Any, where: str) -> np.ndarray:
    return rigid_pose_4x4(v, where, "'transform_matrix'")


def read_transforms(path: str | Path) -> tuple[list[NerfstudioFrame], dict[str, Any]]:
    """Frames (in file order) and the top-level dict of a transforms.json (path or its folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    return parse_transforms(read_json(path, "transforms.json"), path.parent, str(path))


def parse_transforms(
    data: Any, root: Path, path: str = "transforms.json", key: str = "frames"
) -> tuple[list[NerfstudioFrame], dict[str, Any]]:
    """:func:`read_transforms` on an already parsed JSON object; frames from ``data[key]``."""
    if not isinstance(data, dict):
        raise InputError(f"{path}: top level must be a JSON object")
    frames = data.get(key)
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{path}: needs a non-empty '{key}' list")
    out = []
    for i, fr in enumerate(frames):
        where = f"{path}: {key}[{i}]"
        if not isinstance(fr, dict):
            raise InputError(f"{where}: must be an object")
        get = lambda k, fr=fr: fr.get(k, data.get(k))  # noqa: E731 (per-frame value wins)
        fp = fr.get("file_path")
        if not isinstance(fp, str) or not fp:
            raise InputError(f"{where}: needs a 'file_path' string")
        if "transform_matrix" not in fr:
            raise InputError(f"{where}: needs a 'transform_matrix'")
        c2w_gl = _matrix(fr["transform_matrix"], where)
        model = get("camera_model") or "OPENCV"
        if not isinstance(model, str):
            raise InputError(f"{where}: 'camera_model' must be a string")
        if model in _REFUSED:
            raise InputError(f"{where}: camera_model {model} is not supported (pinhole/OPENCV only)")
        if model not in _MODELS:
            raise InputError(f"{where}: unknown camera_model {model!r}")
        vals = {}
        for k in ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x"):
            v = get(k)
            vals[k] = None if v is None else _finite_number(v, k, where)
        if vals["fl_x"] is None and vals["camera_angle_x"] is None:
            raise InputError(f"{where}: needs 'fl_x' (or 'camera_angle_x')")
        if vals["fl_y"] is None:
            vals["fl_y"] = vals["fl_x"]
        for k in ("fl_x", "fl_y", "w", "h"):
            if vals[k] is not None and vals[k] <= 0:
                raise InputError(f"{where}: '{k}' must be positive, got {vals[k]}")
        if vals["camera_angle_x"] is not None and not 0 < vals["camera_angle_x"] < math.pi:
            raise InputError(f"{where}: 'camera_angle_x' must be in (0, pi)")
        dist = {}
        for k in _DIST_KEYS:
            v = get(k)
            if v is not None:
                dist[k] = _finite_number(v, k, where)
        if model == "PINHOLE":
            dist = {}
        if dist.get("k4", 0.0) != 0.0:
            raise InputError(f"{where}: k4 is only meaningful for fisheye models, which are not supported")
        # the c2w of OpenGL axes -> OpenCV axes: flip the camera's y and z columns
        c2w = c2w_gl @ OPENGL_TO_OPENCV.double().numpy()
        fp_depth = fr.get("depth_file_path")
        fp_mask = fr.get("mask_path")
        out.append(
            NerfstudioFrame(
                (root / fp),
                c2w,
                vals["fl_x"],
                vals["fl_y"],
                vals["cx"],
                vals["cy"],
                None if vals["w"] is None else int(vals["w"]),
                None if vals["h"] is None else int(vals["h"]),
                vals["camera_angle_x"],
                {k: v for k, v in dist.items() if v != 0.0},
                model,
                _inside(root, fp_depth, "depth_file_path", where) if isinstance(fp_depth, str) else None,
                _inside(root, fp_mask, "mask_path", where) if isinstance(fp_mask, str) else None,
                {k: v for k, v in fr.items() if k not in ("file_path", "transform_matrix")},
                fp,
            )
        )
    return out, {k: v for k, v in data.items() if k not in ("frames", "test_frames")}


def _inside(root: Path, rel: str, key: str, where: str) -> Path:
    """``root / rel`` when it lies inside ``root`` (resolved, symlinks followed, before anything
    is opened); a file the JSON names outside its own folder is refused."""
    p = root / rel
    base = root.resolve()
    if base != p.resolve() and base not in p.resolve().parents:
        raise InputError(f"{where}: '{key}' {rel!r} points outside the folder of the camera file ({root}); "
                         "camera files may name only files inside their own folder")
    return p


def frames_to_cameras(frames: list[NerfstudioFrame], height: int, width: int) -> Cameras:
    """Cameras for frames whose images are ``height`` x ``width``.

    Intrinsics given for another size (``w``/``h`` in the file, e.g. DL3DV's images_4 next to
    full-size intrinsics) are rescaled; a missing principal point is the image centre.
    """
    Ks, c2ws = [], []
    for f in frames:
        w0 = f.w or width
        h0 = f.h or height
        if abs(w0 / h0 - width / height) > 0.01 * (width / height):
            raise InputError(
                f"{f.file_path}: image is {width}x{height} but transforms say {w0}x{h0} "
                f"(different aspect ratio)"
            )
        fx = f.fx if f.fx is not None else 0.5 * w0 / math.tan(0.5 * f.camera_angle_x)
        fy = f.fy if f.fx is not None else fx
        cx = f.cx if f.cx is not None else w0 / 2.0
        cy = f.cy if f.cy is not None else h0 / 2.0
        sx, sy = width / w0, height / h0
        Ks.append([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1]])
        c2ws.append(f.c2w)
    return Cameras.from_c2w(
        torch.tensor(np.stack(c2ws)), torch.tensor(Ks, dtype=torch.float64), height, width
    )


def write_transforms(
    path: str | Path,
    cameras: Cameras,
    file_paths: list[str],
    *,
    camera_model: str = "PINHOLE",
    dist: dict[str, float] | None = None,
    per_frame_intrinsics: bool = False,
    frame_extra: list[dict] | None = None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a transforms.json (atomic). Shared intrinsics go at the top level (those of the first
    view) unless ``per_frame_intrinsics``; ``frame_extra`` adds keys per frame (e.g. depth paths)."""
    if len(file_paths) != len(cameras):
        raise ValueError(f"{len(cameras)} cameras but {len(file_paths)} file paths")
    K = cameras.K.detach().double().cpu().numpy()
    c2w_gl = cameras.to_opengl_c2w().detach().double().cpu().numpy()

    def intr(i: int) -> dict[str, Any]:
        d: dict[str, Any] = {
            "fl_x": float(K[i, 0, 0]),
            "fl_y": float(K[i, 1, 1]),
            "cx": float(K[i, 0, 2]),
            "cy": float(K[i, 1, 2]),
            "w": cameras.width,
            "h": cameras.height,
        }
        if dist:
            d.update({k: float(v) for k, v in dist.items()})
        return d

    if not per_frame_intrinsics and len(cameras) > 1 and not np.allclose(K, K[:1], rtol=0, atol=0):
        per_frame_intrinsics = True
    data: dict[str, Any] = {"camera_model": camera_model}
    if not per_frame_intrinsics:
        data.update(intr(0))
    frames = []
    for i, fp in enumerate(file_paths):
        fr: dict[str, Any] = {"file_path": fp, "transform_matrix": c2w_gl[i].tolist()}
        if per_frame_intrinsics:
            fr.update(intr(i))
        if frame_extra:
            fr.update(frame_extra[i])
        frames.append(fr)
    data["frames"] = frames
    if extra:
        data.update(extra)
    atomic_write_text(path, json.dumps(data, indent=2))
