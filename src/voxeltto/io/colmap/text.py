"""COLMAP's text format (``cameras.txt``, ``images.txt``, ``points3D.txt``), read and written."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from voxeltto.core.errors import InputError

from ..atomic import atomic_write_text
from .model import CAMERA_MODELS, ColmapCamera, ColmapImage, ColmapModel, ColmapPoints


def _lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a text file ({e})") from e
    return [
        (i + 1, ln.strip())
        for i, ln in enumerate(text.splitlines())
        if ln.strip() and not ln.lstrip().startswith("#")
    ]


def _num(tok: str, kind, path: Path, line: int):
    try:
        v = kind(tok)
    except ValueError as e:
        raise InputError(f"{path}:{line}: expected a number, got {tok!r}") from e
    if kind is float and not math.isfinite(v):
        raise InputError(f"{path}:{line}: non-finite value {tok!r}")
    return v


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cams = {}
    for ln, s in _lines(path):
        t = s.split()
        if len(t) < 4:
            raise InputError(
                f"{path}:{ln}: camera line needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {s!r}"
            )
        model = t[1]
        if model not in CAMERA_MODELS:
            raise InputError(f"{path}:{ln}: unknown camera model {model!r}")
        try:
            cam = ColmapCamera(
                _num(t[0], int, path, ln),
                model,
                _num(t[2], int, path, ln),
                _num(t[3], int, path, ln),
                [_num(x, float, path, ln) for x in t[4:]],
            )
        except ValueError as e:
            raise InputError(f"{path}:{ln}: {e}") from e
        cams[cam.id] = cam
    return cams


def _read_images_txt(path: Path) -> dict[int, ColmapImage]:
    # two lines per image; the point line may be empty, so count raw lines after each header
    try:
        raw = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a text file ({e})") from e
    rows = [(i + 1, r.strip()) for i, r in enumerate(raw) if not r.lstrip().startswith("#")]
    images = {}
    i = 0
    while i < len(rows):
        ln, s = rows[i]
        if not s:
            i += 1
            continue
        t = s.split()
        if len(t) < 10:
            raise InputError(
                f"{path}:{ln}: image line needs IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {s!r}"
            )
        vals = [_num(x, float, path, ln) for x in t[1:8]]
        name = s.split(None, 9)[9]  # the rest of the line as written (a tab or double space kept)
        pts = rows[i + 1][1] if i + 1 < len(rows) else ""
        pt = pts.split()
        if len(pt) % 3:
            raise InputError(f"{path}:{rows[i + 1][0]}: point line must hold X Y POINT3D_ID triples")
        arr = np.array([_num(x, float, path, rows[i + 1][0]) for x in pt], dtype=np.float64).reshape(-1, 3)
        im = ColmapImage(
            _num(t[0], int, path, ln),
            np.array(vals[:4]),
            np.array(vals[4:7]),
            _num(t[8], int, path, ln),
            name,
            arr[:, :2],
            arr[:, 2].astype(np.int64),
        )
        if im.id in images:
            raise InputError(f"{path}:{ln}: duplicate image id {im.id}")
        images[im.id] = im
        i += 2
    return images


def _read_points_txt(path: Path) -> ColmapPoints:
    ids, xyz, rgb, err, tracks = [], [], [], [], []
    for ln, s in _lines(path):
        t = s.split()
        if len(t) < 8 or (len(t) - 8) % 2:
            raise InputError(f"{path}:{ln}: point line needs POINT3D_ID X Y Z R G B ERROR TRACK[] pairs")
        ids.append(_num(t[0], int, path, ln))
        xyz.append([_num(x, float, path, ln) for x in t[1:4]])
        c = [_num(x, int, path, ln) for x in t[4:7]]
        if any(v < 0 or v > 255 for v in c):
            raise InputError(f"{path}:{ln}: colour values must be 0..255")
        rgb.append(c)
        err.append(_num(t[7], float, path, ln))
        tracks.append(np.array([_num(x, int, path, ln) for x in t[8:]], dtype=np.int64).reshape(-1, 2))
    if not ids:
        return ColmapPoints.empty()
    return ColmapPoints(
        np.array(ids, np.int64), np.array(xyz), np.array(rgb, np.uint8), np.array(err), tracks
    )


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest round-trip representation: text models are exact


def _write_text(model: ColmapModel, d: Path) -> None:
    cl = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(model.cameras)}",
    ]
    for c in model.cameras.values():
        cl.append(" ".join([str(c.id), c.model, str(c.width), str(c.height)] + [_fmt(p) for p in c.params]))
    atomic_write_text(d / "cameras.txt", "\n".join(cl) + "\n")
    il = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(model.images)}",
    ]
    for im in model.images.values():
        il.append(
            " ".join(
                [str(im.id)]
                + [_fmt(v) for v in im.qvec]
                + [_fmt(v) for v in im.tvec]
                + [str(im.camera_id), im.name]
            )
        )
        il.append(" ".join(f"{_fmt(x)} {_fmt(y)} {int(p)}" for (x, y), p in zip(im.xys, im.point3D_ids)))
    atomic_write_text(d / "images.txt", "\n".join(il) + "\n")
    pl = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(model.points)}",
    ]
    P = model.points
    for i in range(len(P)):
        tr = " ".join(f"{int(a)} {int(b)}" for a, b in P.tracks[i])
        pl.append(
            " ".join(
                [str(int(P.ids[i]))]
                + [_fmt(v) for v in P.xyz[i]]
                + [str(int(v)) for v in P.rgb[i]]
                + [_fmt(P.error[i])]
            )
            + (" " + tr if tr else "")
        )
    atomic_write_text(d / "points3D.txt", "\n".join(pl) + "\n")
