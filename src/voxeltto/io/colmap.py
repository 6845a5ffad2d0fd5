"""COLMAP sparse models: text and binary read/write, conversion to our cameras, undistortion.

Formats as documented by COLMAP ("Output format" in its manual): ``cameras``, ``images`` and
``points3D`` as ``.txt`` or ``.bin`` (little-endian). COLMAP's conventions match ours: poses are
world-to-camera (qvec w,x,y,z and tvec), OpenCV axes, and the centre of the top-left pixel is
(0.5, 0.5). So K is taken from the parameters unchanged.

Camera models: every model is read and written; :func:`model_to_views` / :func:`colmap_K`
accept SIMPLE_PINHOLE and PINHOLE directly, undistort SIMPLE_RADIAL, RADIAL, OPENCV and
FULL_OPENCV images to a pinhole camera with the same K (``undistort=True``, the default) and
refuse the fisheye/FOV models with a ``ValueError``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from voxeltto.core import Cameras
from voxeltto.core.errors import InputError
from voxeltto.core.geometry import make_w2c, quat_to_rotmat, rotmat_to_quat

from .atomic import atomic_path, atomic_write_text
from .images import natural_key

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
    "model_to_cameras",
    "cameras_to_model",
    "distort_normalized",
    "undistort_normalized",
    "undistort_image",
    "PINHOLE_MODELS",
    "UNDISTORTABLE",
]

# name -> (COLMAP model id, number of parameters)
CAMERA_MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
    "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5),
    "THIN_PRISM_FISHEYE": (10, 12),
}
_MODEL_BY_ID = {v[0]: k for k, v in CAMERA_MODELS.items()}
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
UNDISTORTABLE = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


@dataclass
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # float64

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise InputError(f"unknown COLMAP camera model {self.model!r}")
        self.params = np.asarray(self.params, dtype=np.float64).reshape(-1)
        n = CAMERA_MODELS[self.model][1]
        if self.params.size != n:
            raise InputError(
                f"COLMAP camera {self.id}: model {self.model} takes {n} parameters, got {self.params.size}"
            )
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"COLMAP camera {self.id}: size {self.width}x{self.height} must be positive")
        if not np.isfinite(self.params).all():
            raise InputError(f"COLMAP camera {self.id}: non-finite parameters")


@dataclass
class ColmapImage:
    id: int
    qvec: np.ndarray  # (4,) w, x, y, z, world-to-camera
    tvec: np.ndarray  # (3,)
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))


@dataclass
class ColmapPoints:
    """Sparse points as arrays; tracks[i] is an (L, 2) int array of (image_id, point2D_idx)."""

    ids: np.ndarray  # (P,) int64
    xyz: np.ndarray  # (P, 3) float64
    rgb: np.ndarray  # (P, 3) uint8
    error: np.ndarray  # (P,) float64
    tracks: list[np.ndarray]

    @staticmethod
    def empty() -> ColmapPoints:
        return ColmapPoints(
            np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), []
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass
class ColmapModel:
    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: ColmapPoints = field(default_factory=ColmapPoints.empty)

    def validate(self, where: str = "COLMAP model") -> None:
        for im in self.images.values():
            if im.camera_id not in self.cameras:
                raise InputError(
                    f"{where}: image {im.id} ({im.name}) refers to missing camera {im.camera_id}"
                )
            if not (np.isfinite(im.qvec).all() and np.isfinite(im.tvec).all()):
                raise InputError(f"{where}: image {im.id} ({im.name}) has a non-finite pose")
            if np.linalg.norm(im.qvec) < 1e-8:
                raise InputError(f"{where}: image {im.id} ({im.name}) has a zero quaternion")


# --------------------------------------------------------------------------------------------
# locating a model
# --------------------------------------------------------------------------------------------
def find_model_dir(path: str | Path) -> Path:
    """The folder holding cameras/images(.bin|.txt): ``path`` itself, ``path/sparse/0``,
    ``path/sparse`` or ``path/0``."""
    path = Path(path)
    for cand in (path, path / "sparse" / "0", path / "sparse", path / "0", path / "colmap" / "sparse" / "0"):
        if any((cand / f"cameras{e}").is_file() for e in (".bin", ".txt")):
            return cand
    raise InputError(f"{path}: no COLMAP model found (looked for cameras.bin/.txt in it and in sparse/0)")


# --------------------------------------------------------------------------------------------
# text
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# binary
# --------------------------------------------------------------------------------------------
class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.buf = path.read_bytes()
        self.pos = 0

    def read(self, fmt: str):
        n = struct.calcsize("<" + fmt)
        if self.pos + n > len(self.buf):
            raise InputError(
                f"{self.path}: truncated binary file (needed {n} bytes at offset {self.pos}, "
                f"file has {len(self.buf)})"
            )
        v = struct.unpack_from("<" + fmt, self.buf, self.pos)
        self.pos += n
        return v

    def count(self, min_record: int, what: str) -> int:
        (n,) = self.read("Q")
        if n * min_record > len(self.buf) - self.pos:
            raise InputError(f"{self.path}: header claims {n} {what}, more than the file can hold (corrupt)")
        return n

    def array(self, dtype, n: int) -> np.ndarray:
        dt = np.dtype(dtype).newbyteorder("<")
        nb = dt.itemsize * n
        if self.pos + nb > len(self.buf):
            raise InputError(f"{self.path}: truncated binary file at offset {self.pos}")
        a = np.frombuffer(self.buf, dtype=dt, count=n, offset=self.pos)
        self.pos += nb
        return a

    def cstring(self) -> str:
        end = self.buf.find(b"\x00", self.pos)
        if end < 0:
            raise InputError(f"{self.path}: truncated binary file (unterminated image name)")
        s = self.buf[self.pos : end]
        self.pos = end + 1
        try:
            return s.decode("utf-8")
        except UnicodeDecodeError as e:
            raise InputError(f"{self.path}: image name is not UTF-8 (corrupt file?)") from e

    def done(self) -> None:
        if self.pos != len(self.buf):
            raise InputError(
                f"{self.path}: {len(self.buf) - self.pos} unexpected trailing bytes (corrupt file?)"
            )


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    r = _Reader(path)
    cams = {}
    for _ in range(r.count(24, "cameras")):
        cid, mid, w, h = r.read("iiQQ")
        if mid not in _MODEL_BY_ID:
            raise InputError(f"{path}: unknown camera model id {mid} for camera {cid}")
        model = _MODEL_BY_ID[mid]
        params = r.array(np.float64, CAMERA_MODELS[model][1])
        try:
            cams[cid] = ColmapCamera(cid, model, int(w), int(h), params.copy())
        except ValueError as e:
            raise InputError(f"{path}: {e}") from e
    r.done()
    return cams


def _read_images_bin(path: Path) -> dict[int, ColmapImage]:
    r = _Reader(path)
    images = {}
    for _ in range(r.count(64 + 1 + 8, "images")):
        vals = r.read("idddddddi")
        name = r.cstring()
        n2d = r.count(24, "2-D points")
        rec = r.array(np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")]), n2d)
        q, t = np.array(vals[1:5]), np.array(vals[5:8])
        if not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise InputError(f"{path}: image {vals[0]} ({name}) has a non-finite pose")
        images[vals[0]] = ColmapImage(
            vals[0],
            q,
            t,
            vals[8],
            name,
            np.stack([rec["x"], rec["y"]], -1).astype(np.float64),
            rec["id"].astype(np.int64),
        )
    r.done()
    return images


def _read_points_bin(path: Path) -> ColmapPoints:
    r = _Reader(path)
    n = r.count(43 + 8, "points")
    ids, xyz, rgb, err, tracks = (
        np.zeros(n, np.int64),
        np.zeros((n, 3)),
        np.zeros((n, 3), np.uint8),
        np.zeros(n),
        [],
    )
    for i in range(n):
        v = r.read("QdddBBBd")
        ids[i], xyz[i], rgb[i], err[i] = v[0], v[1:4], v[4:7], v[7]
        tl = r.count(8, "track entries")
        tracks.append(r.array(np.int32, 2 * tl).reshape(-1, 2).astype(np.int64))
    r.done()
    return ColmapPoints(ids, xyz, rgb, err, tracks)


def _write_binary(model: ColmapModel, d: Path) -> None:
    out = [struct.pack("<Q", len(model.cameras))]
    for c in model.cameras.values():
        out.append(struct.pack("<iiQQ", c.id, CAMERA_MODELS[c.model][0], c.width, c.height))
        out.append(np.asarray(c.params, "<f8").tobytes())
    with atomic_path(d / "cameras.bin") as tmp:
        tmp.write_bytes(b"".join(out))
    out = [struct.pack("<Q", len(model.images))]
    for im in model.images.values():
        out.append(struct.pack("<idddddddi", im.id, *map(float, im.qvec), *map(float, im.tvec), im.camera_id))
        out.append(im.name.encode("utf-8") + b"\x00")
        out.append(struct.pack("<Q", len(im.point3D_ids)))
        rec = np.zeros(len(im.point3D_ids), np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")]))
        if len(rec):
            rec["x"], rec["y"], rec["id"] = im.xys[:, 0], im.xys[:, 1], im.point3D_ids
        out.append(rec.tobytes())
    with atomic_path(d / "images.bin") as tmp:
        tmp.write_bytes(b"".join(out))
    P = model.points
    out = [struct.pack("<Q", len(P))]
    for i in range(len(P)):
        out.append(
            struct.pack(
                "<QdddBBBd", int(P.ids[i]), *map(float, P.xyz[i]), *map(int, P.rgb[i]), float(P.error[i])
            )
        )
        out.append(struct.pack("<Q", len(P.tracks[i])))
        out.append(np.asarray(P.tracks[i], "<i4").tobytes())
    with atomic_path(d / "points3D.bin") as tmp:
        tmp.write_bytes(b"".join(out))


# --------------------------------------------------------------------------------------------
# public read / write
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# conversion
# --------------------------------------------------------------------------------------------
def colmap_K(cam: ColmapCamera) -> np.ndarray:
    """(3, 3) pixel intrinsics (float64) of any non-fisheye model (distortion not included)."""
    p = cam.params
    if cam.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif cam.model in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
    else:
        raise InputError(
            f"COLMAP camera {cam.id}: model {cam.model} is not supported (fisheye/FOV models "
            f"need a dedicated undistortion; supported: {PINHOLE_MODELS + UNDISTORTABLE})"
        )
    if fx <= 0 or fy <= 0:
        raise InputError(f"COLMAP camera {cam.id}: focal lengths must be positive")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _dist_coeffs(cam: ColmapCamera) -> dict[str, float]:
    p = cam.params
    if cam.model in PINHOLE_MODELS:
        return {}
    if cam.model == "SIMPLE_RADIAL":
        return {"k1": p[3]}
    if cam.model == "RADIAL":
        return {"k1": p[3], "k2": p[4]}
    if cam.model == "OPENCV":
        return dict(zip(("k1", "k2", "p1", "p2"), p[4:8]))
    if cam.model == "FULL_OPENCV":
        return dict(zip(("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), p[4:12]))
    colmap_K(cam)  # raises the refusal
    return {}


def distort_normalized(xy: Tensor, dist: dict[str, float]) -> Tensor:
    """Apply the OpenCV (FULL_OPENCV superset) distortion to normalised coordinates (..., 2)."""
    g = lambda k: float(dist.get(k, 0.0))  # noqa: E731
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    num = 1 + r2 * (g("k1") + r2 * (g("k2") + r2 * g("k3")))
    den = 1 + r2 * (g("k4") + r2 * (g("k5") + r2 * g("k6")))
    rad = num / den
    p1, p2 = g("p1"), g("p2")
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return torch.stack([xd, yd], -1)


def undistort_normalized(xy_d: Tensor, dist: dict[str, float], iters: int = 50) -> Tensor:
    """Invert :func:`distort_normalized` by fixed-point iteration (as OpenCV does)."""
    xy = xy_d.clone()
    for _ in range(iters):
        err = distort_normalized(xy, dist) - xy_d
        xy = xy - err
    return xy


def undistort_image(image: Tensor, K: np.ndarray | Tensor, dist: dict[str, float]) -> tuple[Tensor, Tensor]:
    """Resample a distorted image (C, H, W) into the pinhole camera with the same K and size.

    Returns (image, valid (H, W) bool): pixels whose source falls outside the input are 0 and
    invalid. Pixel centres at +0.5 on both sides.
    """
    C, H, W = image.shape
    K = torch.as_tensor(K, dtype=torch.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ys = torch.arange(H, dtype=torch.float64) + 0.5
    xs = torch.arange(W, dtype=torch.float64) + 0.5
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    xy = torch.stack([(gx - cx) / fx, (gy - cy) / fy], -1)
    xyd = distort_normalized(xy, dist)
    u, v = xyd[..., 0] * fx + cx, xyd[..., 1] * fy + cy
    grid = torch.stack([2 * u / W - 1, 2 * v / H - 1], -1).to(image.dtype)
    out = F.grid_sample(image[None], grid[None], mode="bilinear", padding_mode="zeros", align_corners=False)[
        0
    ]
    valid = (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
    return out * valid.to(out.dtype), valid


def model_to_cameras(
    model: ColmapModel, names: list[str] | None = None
) -> tuple[Cameras, list[str], list[dict]]:
    """Our cameras for the images (sorted by name, or in ``names`` order), their names and each
    view's distortion coefficients ({} for pinhole). All images must share one size."""
    ims = {im.name: im for im in model.images.values()}
    if names is None:
        names = sorted(ims, key=natural_key)
    missing = [n for n in names if n not in ims]
    if missing:
        raise InputError(f"COLMAP model has no image(s) {missing[:5]}")
    if not names:
        raise InputError("COLMAP model has no images")
    cams = [model.cameras[ims[n].camera_id] for n in names]
    sizes = {(c.height, c.width) for c in cams}
    if len(sizes) > 1:
        raise InputError(f"COLMAP images use cameras of different sizes {sorted(sizes)}; load them in groups")
    K = torch.from_numpy(np.stack([colmap_K(c) for c in cams]))
    q = torch.from_numpy(np.stack([ims[n].qvec for n in names]))
    t = torch.from_numpy(np.stack([ims[n].tvec for n in names]))
    w2c = make_w2c(quat_to_rotmat(q), t)
    h, w = sizes.pop()
    return Cameras(w2c, K, h, w), list(names), [_dist_coeffs(c) for c in cams]


def cameras_to_model(
    cameras: Cameras, names: list[str], *, shared_intrinsics: bool = False, points: ColmapPoints | None = None
) -> ColmapModel:
    """A COLMAP model (PINHOLE cameras) of our cameras; image ids 1..N in order."""
    if len(names) != len(cameras):
        raise ValueError(f"{len(cameras)} cameras but {len(names)} names")
    K = cameras.K.detach().double().cpu().numpy()
    w2c = cameras.w2c.detach().double().cpu()
    q = rotmat_to_quat(w2c[:, :3, :3]).numpy()
    t = w2c[:, :3, 3].numpy()
    cams, ims = {}, {}
    for i, name in enumerate(names):
        cid = 1 if shared_intrinsics else i + 1
        if cid not in cams:
            cams[cid] = ColmapCamera(
                cid,
                "PINHOLE",
                cameras.width,
                cameras.height,
                [K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]],
            )
        ims[i + 1] = ColmapImage(i + 1, q[i], t[i], cid, name)
    return ColmapModel(cams, ims, points if points is not None else ColmapPoints.empty())
