"""COLMAP's binary format (``cameras.bin``, ``images.bin``, ``points3D.bin``, little-endian), read
and written."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from voxeltto.core.errors import InputError

from ..atomic import atomic_path
from .model import _MODEL_BY_ID, CAMERA_MODELS, ColmapCamera, ColmapImage, ColmapModel, ColmapPoints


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
