"""Niantic's SPZ (version 3): a gzip-compressed, quantised 3DGS scene, written with numpy.

Layout (github.com/nianticlabs/spz, the format's README; little-endian): a 16-byte header
``magic "NGSP" (u32 0x5053474e), version u32 = 3, N u32, sh_degree u8, fractional_bits u8,
flags u8 (bit 0: trained antialiased), reserved u8``, then six blocks, each all Gaussians in order:

* positions: 3 x signed 24-bit fixed point per Gaussian, ``round(x * 2^fractional_bits)``;
* alphas: u8, ``round(255 * opacity)``;
* colours: 3 x u8, the SH DC coefficient as ``round(255 * (0.5 + 0.15 * f_dc))`` (SPZ's own colour
  scale, not SH_C0);
* scales: 3 x u8, ``round(16 * (log(scale) + 10))``;
* rotations: u32 "smallest three": the index (2 bits, top) of the quaternion's largest
  component in (x, y, z, w) order, made positive, then the other three in that order as 10-bit
  values (sign bit 9, magnitude ``round(511 * |q| / sqrt(1/2))``), the last in the lowest bits;
* SH: the rest coefficients, u8 each, coefficient-major with the three channels inner,
  ``128 + 128 * f``, quantised to 5 bits for band 1 and 4 bits above (as SPZ's encoder does:
  fewer distinct bytes compress better, within the format's 8-bit precision).

The whole file (header included) is one gzip stream. Coordinates are written as they are (SPZ's
"unspecified" frame: the scene's OpenCV world). ``fractional_bits`` is the largest (<= 16) that
keeps every position in range, 12 for a scene within +-2048 units.
"""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np

from voxeltto.core import Gaussians
from voxeltto.core.errors import InputError

from .atomic import atomic_write_bytes

__all__ = ["SPZ_VERSION", "gaussians_to_spz_bytes", "write_spz"]

SPZ_MAGIC = 0x5053474E
SPZ_VERSION = 3
COLOR_SCALE = 0.15
_INT24 = (1 << 23) - 1


def _fractional_bits(means: np.ndarray) -> int:
    reach = float(np.abs(means).max()) if len(means) else 0.0
    if reach == 0.0:
        return 16
    bits = int(math.floor(math.log2(_INT24 / reach)))
    if bits < 0:
        raise InputError(f"positions up to {reach:.3g} do not fit SPZ's 24-bit fixed point; scale the scene "
                         "down")
    return min(bits, 16)


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def _int24(v: np.ndarray) -> np.ndarray:
    """(N, 3) int -> (N, 9) bytes, each component 3 little-endian bytes, two's complement."""
    u = (v.astype(np.int64) & 0xFFFFFF).astype(np.uint32)
    b = np.stack([u & 0xFF, (u >> 8) & 0xFF, (u >> 16) & 0xFF], axis=-1)  # (N, 3, 3)
    return b.astype(np.uint8).reshape(len(v), 9)


def _smallest_three(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (w, x, y, z) -> (N,) u32 (module docstring)."""
    q = q_wxyz[:, [1, 2, 3, 0]].astype(np.float64)  # x, y, z, w
    q /= np.linalg.norm(q, axis=1, keepdims=True).clip(1e-12)
    largest = np.abs(q).argmax(1)
    q *= np.where(q[np.arange(len(q)), largest] < 0, -1.0, 1.0)[:, None]
    packed = np.zeros(len(q), dtype=np.uint64)
    for j in range(4):
        v = q[:, j]
        mag = np.clip(np.rint(np.abs(v) / math.sqrt(0.5) * 511), 0, 511).astype(np.uint64)
        code = (np.where(v < 0, 1, 0).astype(np.uint64) << 9) | mag
        packed = np.where(largest == j, packed, (packed << 10) | code)
    return (packed | (largest.astype(np.uint64) << 30)).astype(np.uint32)


def _sh_bytes(rest: np.ndarray) -> np.ndarray:
    """(N, K-1, 3) rest coefficients -> (N, 3 (K-1)) u8, band 1 on 5 bits, higher bands on 4."""
    b = np.clip(np.rint(rest * 128.0 + 128.0), 0, 255)
    bits = np.where(np.arange(rest.shape[1]) < 3, 5, 4)[None, :, None]
    step = 2.0 ** (8 - bits)
    q = np.clip(np.floor((b + step / 2) / step) * step, 0, 255)
    return q.astype(np.uint8).reshape(len(rest), -1)


def gaussians_to_spz_bytes(gaussians: Gaussians, *, antialiased: bool = False) -> bytes:
    """The SPZ v3 file of ``gaussians`` (SH degree 0-3), gzip-compressed."""
    g = gaussians.detach().to("cpu")
    n = len(g)
    means = g.means.double().numpy()
    fb = _fractional_bits(means)
    pos = np.clip(np.rint(means * (1 << fb)), -_INT24, _INT24)
    sh = g.sh.double().numpy()  # (N, K, 3)
    degree = g.sh_degree
    header = np.array([SPZ_MAGIC, SPZ_VERSION, n], dtype="<u4").tobytes() + \
        bytes([degree, fb, 1 if antialiased else 0, 0])
    blocks = [
        _int24(pos),
        _u8(255.0 * g.opacities.double().numpy()),
        _u8(255.0 * (0.5 + COLOR_SCALE * sh[:, 0, :])),
        _u8(16.0 * (np.log(np.maximum(g.scales.double().numpy(), 1e-30)) + 10.0)),
        _smallest_three(g.quats.double().numpy()).astype("<u4"),
        _sh_bytes(sh[:, 1:, :]) if degree > 0 else np.zeros((n, 0), np.uint8),
    ]
    payload = header + b"".join(np.ascontiguousarray(b).tobytes() for b in blocks)
    return gzip.compress(payload, compresslevel=9, mtime=0)


def write_spz(path: str | Path, gaussians: Gaussians, *, antialiased: bool = False) -> Path:
    """Write ``gaussians`` as an SPZ file, atomically."""
    path = Path(path)
    atomic_write_bytes(path, gaussians_to_spz_bytes(gaussians, antialiased=antialiased))
    return path
