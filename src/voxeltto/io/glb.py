"""Binary glTF 2.0 (``.glb``) point clouds with per-point colours.

Layout (glTF 2.0 spec, section "Binary glTF Layout"): a 12-byte header (magic ``glTF``, version 2,
total length), a JSON chunk padded with spaces to 4 bytes, and a BIN chunk padded with zeros.
One mesh with one primitive in ``mode`` 0 (POINTS) and two vertex attributes, each in its own
bufferView (target ARRAY_BUFFER):

* ``POSITION``: float32 VEC3, with the ``min`` / ``max`` bounds the spec requires;
* ``COLOR_0``: unsigned-byte normalised VEC4 (RGBA; 4 bytes so every element is 4-byte aligned, as
  the spec requires of vertex attributes).

glTF is y-up with the camera looking down -z (OpenGL axes); our worlds are OpenCV (y down, z
forward). With ``opencv_to_gltf`` (the default) points are mapped (x, y, z) -> (x, -y, -z) so a
scene in the first camera's frame appears upright; :func:`read_glb_points` undoes it.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from voxeltto.core.errors import InputError

from ..core.gaussians import Gaussians
from ..core.sh import sh_to_rgb
from .atomic import atomic_write_bytes

__all__ = ["glb_points_bytes", "write_glb_points", "write_glb_gaussians", "read_glb_points"]

_MAGIC = 0x46546C67  # "glTF"
_JSON = 0x4E4F534A  # "JSON"
_BIN = 0x004E4942  # "BIN\0"
_FLOAT, _UBYTE = 5126, 5121
_ARRAY_BUFFER = 34962
_FLIP = np.array([1.0, -1.0, -1.0])


def _as_np(name: str, x, cols: int) -> np.ndarray:
    a = x.detach().cpu().double().numpy() if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != cols:
        raise ValueError(f"{name} must have shape (P, {cols}), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains non-finite values")
    return a


def glb_points_bytes(points, colors=None, *, opencv_to_gltf: bool = True,
                     generator: str = "voxeltto") -> bytes:
    """GLB bytes of a coloured point cloud. points: (P, 3); colors: (P, 3) or (P, 4) in [0, 1]
    (default white)."""
    pts = _as_np("points", points, 3)
    n = len(pts)
    if n == 0:
        raise ValueError("cannot write an empty point cloud to glTF (accessor count must be >= 1)")
    if colors is None:
        rgba = np.full((n, 4), 255, dtype=np.uint8)
    else:
        c = _as_np("colors", colors, colors.shape[1] if getattr(colors, "ndim", 0) == 2 else 3)
        if c.shape[0] != n or c.shape[1] not in (3, 4):
            raise ValueError(f"colors must have shape ({n}, 3) or ({n}, 4), got {c.shape}")
        if c.shape[1] == 3:
            c = np.concatenate([c, np.ones((n, 1))], axis=1)
        rgba = np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8)
    if opencv_to_gltf:
        pts = pts * _FLIP
    pos = pts.astype("<f4")
    pos_bytes = pos.tobytes()
    col_bytes = rgba.tobytes()
    # both blocks are multiples of 4 bytes (12 and 4 per point): no padding between views
    bin_chunk = pos_bytes + col_bytes
    doc = {
        "asset": {"version": "2.0", "generator": generator},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "points"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 1}, "mode": 0}]}],
        "buffers": [{"byteLength": len(bin_chunk)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(pos_bytes), "target": _ARRAY_BUFFER},
            {"buffer": 0, "byteOffset": len(pos_bytes), "byteLength": len(col_bytes),
             "target": _ARRAY_BUFFER},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": _FLOAT, "count": n, "type": "VEC3",
             "min": pos.min(axis=0).astype(float).tolist(), "max": pos.max(axis=0).astype(float).tolist()},
            {"bufferView": 1, "componentType": _UBYTE, "normalized": True, "count": n, "type": "VEC4"},
        ],
    }
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    bin_chunk += b"\0" * (-len(bin_chunk) % 4)
    total = 12 + 8 + len(js) + 8 + len(bin_chunk)
    return b"".join([
        struct.pack("<III", _MAGIC, 2, total),
        struct.pack("<II", len(js), _JSON), js,
        struct.pack("<II", len(bin_chunk), _BIN), bin_chunk,
    ])


def write_glb_points(path: str | Path, points, colors=None, *, opencv_to_gltf: bool = True) -> Path:
    """Write a coloured point cloud as ``.glb``, atomically. Returns the path."""
    path = Path(path)
    atomic_write_bytes(path, glb_points_bytes(points, colors, opencv_to_gltf=opencv_to_gltf))
    return path


def write_glb_gaussians(path: str | Path, gaussians: Gaussians, *, min_opacity: float = 0.0,
                        opencv_to_gltf: bool = True) -> Path:
    """Gaussian means as points coloured by their DC colour (alpha = opacity); Gaussians with
    opacity below ``min_opacity`` are left out."""

    g = gaussians.detach()
    keep = g.opacities >= min_opacity
    if not bool(keep.any()):
        raise InputError(f"no Gaussian has opacity >= {min_opacity}; nothing to export")
    g = g.select(keep)
    rgba = torch.cat([sh_to_rgb(g.sh[:, 0, :]).clamp(0, 1), g.opacities[:, None]], dim=1)
    return write_glb_points(path, g.means, rgba, opencv_to_gltf=opencv_to_gltf)


def read_glb_points(path: str | Path, *, opencv_to_gltf: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Points (P, 3) float32 and colours (P, 4) uint8 of a GLB written by :func:`write_glb_points`
    (first primitive's POSITION / COLOR_0; tightly packed views)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) < 20:
        raise InputError(f"{path} is too short to be a GLB file")
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != _MAGIC or version != 2:
        raise InputError(f"{path} is not a glTF 2.0 binary (magic {magic:#x}, version {version})")
    if total != len(data):
        raise InputError(f"{path}: header says {total} bytes, file has {len(data)}")
    off = 12
    doc, blob = None, b""
    while off < len(data):
        length, kind = struct.unpack_from("<II", data, off)
        chunk = data[off + 8: off + 8 + length]
        if kind == _JSON:
            doc = json.loads(chunk.decode("utf-8"))
        elif kind == _BIN:
            blob = chunk
        off += 8 + length
    if doc is None:
        raise InputError(f"{path} has no JSON chunk")
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]

    def accessor(i: int, dtype, width: int) -> np.ndarray:
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        count = acc["count"]
        return np.frombuffer(blob, dtype=dtype, count=count * width, offset=start).reshape(count, width)

    pts = accessor(attrs["POSITION"], "<f4", 3).copy()
    if opencv_to_gltf:
        pts = pts * _FLIP.astype(np.float32)
    cols = accessor(attrs["COLOR_0"], np.uint8, 4).copy() if "COLOR_0" in attrs else None
    return pts, cols
