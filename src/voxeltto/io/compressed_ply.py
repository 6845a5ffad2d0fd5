"""PlayCanvas's compressed PLY (what SuperSplat and splat-transform write as ``.compressed.ply``).

A binary little-endian PLY with three elements:

* ``chunk`` (one per 256 Gaussians, in file order): 18 floats, the chunk's min and max of the
  positions (``min_x .. max_z``), of the log-scales (``min_scale_x .. max_scale_z``) and of the DC
  colours ``0.5 + SH_C0 f_dc`` (``min_r .. max_b``);
* ``vertex``: four uint32 per Gaussian, each quantity as a fraction of its chunk's range
  (``round(t (2^b - 1))``): ``packed_position`` and ``packed_scale`` x / y / z on 11 / 10 / 11 bits
  (x in the top bits); ``packed_color`` r, g, b, opacity on 8 bits each (r on top; the opacity
  itself, not relative); ``packed_rotation`` the index of the quaternion's largest component
  (w, x, y, z order, made positive) in the top 2 bits, then the other three in that order on
  10 bits each as ``0.5 + q sqrt(2) / 2``;
* ``sh`` (when the degree is above 0): the rest coefficients in the reference PLY order
  (``f_rest_*``), one byte each, ``trunc(256 (f / 8 + 0.5))`` clamped to 0..255.

The Gaussians are written in Morton order of their positions (10 bits an axis), so that each
chunk's 256 are close in space and its ranges are tight: the quantisation step is then a
fraction of a chunk, not of the scene.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from voxeltto.core import Gaussians
from voxeltto.core.sh import SH_C0

from .atomic import atomic_path

__all__ = ["CHUNK", "write_compressed_ply"]

CHUNK = 256
_CHUNK_PROPS = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
                "min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z",
                "min_r", "min_g", "min_b", "max_r", "max_g", "max_b"]
_VERTEX_PROPS = ["packed_position", "packed_rotation", "packed_scale", "packed_color"]


def _morton_order(p: np.ndarray) -> np.ndarray:
    lo, hi = p.min(0), p.max(0)
    q = np.floor((p - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023.0).clip(0, 1023).astype(np.uint64)

    def spread(v: np.ndarray) -> np.ndarray:  # 10 bits -> every third bit of 30
        v = (v | (v << 16)) & 0x030000FF
        v = (v | (v << 8)) & 0x0300F00F
        v = (v | (v << 4)) & 0x030C30C3
        return (v | (v << 2)) & 0x09249249

    code = spread(q[:, 0]) << 2 | spread(q[:, 1]) << 1 | spread(q[:, 2])
    return np.argsort(code, kind="stable")


def _chunk_ranges(v: np.ndarray, n_chunks: int) -> tuple[np.ndarray, np.ndarray]:
    """Per chunk min and max of (N, C) values (the last chunk may be short)."""
    pad = n_chunks * CHUNK - len(v)
    lo = np.concatenate([v, np.full((pad, v.shape[1]), np.inf)]).reshape(n_chunks, CHUNK, -1).min(1)
    hi = np.concatenate([v, np.full((pad, v.shape[1]), -np.inf)]).reshape(n_chunks, CHUNK, -1).max(1)
    return lo, hi


def _unorm(v: np.ndarray, lo: np.ndarray, hi: np.ndarray, bits: int) -> np.ndarray:
    span = hi - lo
    t = np.where(span > 0, (v - lo) / np.where(span > 0, span, 1.0), 0.0)
    return np.rint(t.clip(0.0, 1.0) * ((1 << bits) - 1)).astype(np.uint32)


def _pack_11_10_11(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    x, y, z = (_unorm(v[:, c], lo[:, c], hi[:, c], b) for c, b in enumerate((11, 10, 11)))
    return (x << 21) | (y << 11) | z


def _pack_rotation(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=1, keepdims=True).clip(1e-12)
    largest = np.abs(q).argmax(1)
    q = q * np.where(q[np.arange(len(q)), largest] < 0, -1.0, 1.0)[:, None]
    packed = largest.astype(np.uint32) << 30
    shift = np.full(len(q), 20, dtype=np.uint32)
    for j in range(4):
        code = np.rint((q[:, j] * math.sqrt(0.5) + 0.5).clip(0, 1) * 1023).astype(np.uint32)
        use = largest != j
        packed = np.where(use, packed | (code << shift), packed)
        shift = np.where(use, shift - 10, shift)
    return packed


def write_compressed_ply(path: str | Path, gaussians: Gaussians) -> Path:
    """Write ``gaussians`` as a PlayCanvas compressed PLY, atomically (module docstring)."""
    g = gaussians.detach().to("cpu")
    n = len(g)
    order = _morton_order(g.means.double().numpy()) if n else np.zeros(0, np.int64)
    pos = g.means.double().numpy()[order]
    log_s = np.log(np.maximum(g.scales.double().numpy()[order], 1e-30))
    sh = g.sh.double().numpy()[order]
    col = 0.5 + SH_C0 * sh[:, 0, :]
    alpha = g.opacities.double().numpy()[order]
    n_chunks = max(1, math.ceil(n / CHUNK)) if n else 0
    chunk = np.zeros((n_chunks, 18), np.float32)
    vertex = np.zeros((n, 4), np.uint32)
    if n:
        ci = np.arange(n) // CHUNK
        for k, v in enumerate((pos, log_s, col)):
            lo, hi = _chunk_ranges(v, n_chunks)
            chunk[:, 6 * k:6 * k + 3], chunk[:, 6 * k + 3:6 * k + 6] = lo, hi
            # the float32 ranges as written, so that the reader's lerp inverts this quantisation
            lo = chunk[ci, 6 * k:6 * k + 3].astype(np.float64)
            hi = chunk[ci, 6 * k + 3:6 * k + 6].astype(np.float64)
            if k == 0:
                vertex[:, 0] = _pack_11_10_11(v, lo, hi)
            elif k == 1:
                vertex[:, 2] = _pack_11_10_11(v, lo, hi)
            else:
                rgb = [_unorm(v[:, c], lo[:, c], hi[:, c], 8) for c in range(3)]
                a = np.rint(alpha.clip(0, 1) * 255).astype(np.uint32)
                vertex[:, 3] = (rgb[0] << 24) | (rgb[1] << 16) | (rgb[2] << 8) | a
        vertex[:, 1] = _pack_rotation(g.quats.double().numpy()[order])
    k_rest = sh.shape[1] - 1
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * k_rest)  # channel-major: the f_rest order
    sh_bytes = np.trunc((rest / 8.0 + 0.5) * 256.0).clip(0, 255).astype(np.uint8)
    lines = ["ply", "format binary_little_endian 1.0", "comment written by voxeltto",
             f"element chunk {n_chunks}", *[f"property float {p}" for p in _CHUNK_PROPS],
             f"element vertex {n}", *[f"property uint {p}" for p in _VERTEX_PROPS]]
    if k_rest:
        lines += [f"element sh {n}", *[f"property uchar f_rest_{i}" for i in range(3 * k_rest)]]
    header = ("\n".join(lines) + "\nend_header\n").encode("ascii")
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(chunk.astype("<f4").tobytes())
            f.write(vertex.astype("<u4").tobytes())
            if k_rest:
                f.write(sh_bytes.tobytes())
    return path
