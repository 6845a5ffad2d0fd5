"""antimatter15 ``.splat`` files (the WebGL splat viewer's compact format).

No header; N records of 32 bytes, little-endian::

    offset  size  type        content
    0       12    3 x f32     position x, y, z
    12      12    3 x f32     linear scales sx, sy, sz (exp of the 3DGS log scales)
    24      4     4 x u8      colour R, G, B (from the SH DC band, 0.5 + C0 * dc, times 255) and
                              opacity A (activated opacity times 255)
    28      4     4 x u8      rotation (w, x, y, z) of the unit quaternion, mapped q * 128 + 128

Records are sorted by decreasing ``sx * sy * sz * opacity`` as the original converter does (big,
opaque splats first). Only the view-independent DC colour survives; higher SH bands are dropped.
The original converter truncates to uint8; we round to nearest (within 1/255 of it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from voxeltto.core.errors import InputError, InputNotFoundError

from ..core.gaussians import Gaussians
from ..core.sh import SH_C0
from .atomic import atomic_write_bytes

__all__ = ["SPLAT_DTYPE", "gaussians_to_splat_bytes", "write_splat", "read_splat"]

SPLAT_DTYPE = np.dtype([("position", "<f4", (3,)), ("scale", "<f4", (3,)), ("rgba", "u1", (4,)),
                        ("rot", "u1", (4,))])
assert SPLAT_DTYPE.itemsize == 32


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def gaussians_to_splat_bytes(gaussians: Gaussians, *, sort: bool = True) -> bytes:
    """The ``.splat`` bytes of ``gaussians`` (32 per Gaussian)."""
    g = gaussians.detach().to(device="cpu", dtype=torch.float64)
    g.validate()  # finite, non-degenerate quaternions, scales >= 0, opacities in [0, 1]
    means = g.means.numpy()
    scales = g.scales.numpy()
    opac = g.opacities.numpy()
    rgb = 0.5 + SH_C0 * g.sh[:, 0, :].numpy()
    q = g.quats.numpy()
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    rec = np.empty(len(g), dtype=SPLAT_DTYPE)
    rec["position"] = means
    rec["scale"] = scales
    rec["rgba"] = _u8(np.concatenate([rgb, opac[:, None]], axis=1) * 255.0)
    rec["rot"] = _u8(q * 128.0 + 128.0)
    if sort:
        rec = rec[np.argsort(-(scales.prod(axis=1) * opac), kind="stable")]
    return rec.tobytes()


def write_splat(path: str | Path, gaussians: Gaussians, *, sort: bool = True) -> Path:
    """Write ``gaussians`` as a ``.splat`` file, atomically. Returns the path."""
    path = Path(path)
    atomic_write_bytes(path, gaussians_to_splat_bytes(gaussians, sort=sort))
    return path


def read_splat(path: str | Path) -> Gaussians:
    """Decode a ``.splat`` file into :class:`Gaussians` (SH degree 0; colours and rotations carry the
    file's 8-bit quantisation)."""
    path = Path(path)
    if not path.is_file():
        raise InputNotFoundError(f".splat file {path} does not exist")
    data = path.read_bytes()
    if len(data) % SPLAT_DTYPE.itemsize:
        raise InputError(f"{path}: {len(data)} bytes is not a whole number of 32-byte splat records")
    rec = np.frombuffer(data, dtype=SPLAT_DTYPE)
    rgba = rec["rgba"].astype(np.float64) / 255.0
    q = (rec["rot"].astype(np.float64) - 128.0) / 128.0
    dc = (rgba[:, :3] - 0.5) / SH_C0
    f = torch.float32
    return Gaussians(
        torch.from_numpy(rec["position"].copy()).to(f),
        torch.from_numpy(q).to(f),
        torch.from_numpy(rec["scale"].copy()).to(f),
        torch.from_numpy(rgba[:, 3]).to(f),
        torch.from_numpy(dc[:, None, :]).to(f),
    )
