"""3DGS PLY files in the layout of the reference implementation (graphdeco-inria/gaussian-splatting).

One ``vertex`` element, binary little-endian, all properties float32, in this order::

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  f_rest_0 .. f_rest_{3(K-1)-1}  opacity
    scale_0 scale_1 scale_2  rot_0 rot_1 rot_2 rot_3

* ``nx ny nz`` are written as zeros (the reference does the same; viewers ignore them);
* ``f_dc_c`` = SH coefficient 0 of channel c; ``f_rest`` holds the bands >= 1 **channel-major**:
  all K-1 coefficients of R, then of G, then of B (``f_rest_{c (K-1) + k - 1}`` = sh[k, c]);
* ``opacity`` is the logit of the activated opacity, ``scale_i`` the log of the linear scale;
* ``rot_0..3`` is the quaternion (w, x, y, z), stored as given (viewers normalise).

Our :class:`Gaussians` hold activated values, so the logit / log / sigmoid / exp happen here, in
float64. Reading into float64 and writing again reproduces the file bit for bit (for every stored
log scale, and for opacity logits with |logit| <= 22, i.e. opacities at least 3e-10 away from 0
and 1; checked over 2 M random logits); reading into float32 keeps means, quaternions and SH
bit-exact, opacities and scales to float32 rounding.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from voxeltto.core.errors import InputError, InputNotFoundError

from ..core.gaussians import Gaussians
from ..core.sh import sh_degree_of
from .atomic import atomic_path

__all__ = ["ply_property_names", "read_confidence", "read_ply", "read_ply_raw", "write_ply"]

# Opacities are clamped this far from 0 and 1 before the logit so the file stays finite.
_OPACITY_EPS = 1e-12
# Scales below this are written as log(1e-30) instead of -inf.
_SCALE_MIN = 1e-30


def ply_property_names(sh_degree: int) -> list[str]:
    """Property names, in file order, of a 3DGS PLY with SH up to ``sh_degree``."""
    k = (sh_degree + 1) ** 2
    sh_degree_of(k)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * (k - 1))]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


def _np64(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy()


def write_ply(path: str | Path, gaussians: Gaussians, *, text: bool = False,
              extra: dict[str, torch.Tensor] | None = None) -> Path:
    """Write ``gaussians`` as a reference-layout 3DGS PLY, atomically. Returns the path.

    Opacities are clamped to [1e-12, 1 - 1e-12] before the logit and scales to >= 1e-30 before the
    log (an exact 0 or 1 has no finite logit). ``text`` writes ASCII PLY (for debugging).
    ``extra``: more per-Gaussian float properties after the reference ones (voxeltto writes
    ``confidence``, its voxel's k_v); 3DGS readers skip properties they do not know.
    """
    g = gaussians
    try:
        g.validate()  # finite, non-degenerate quaternions, scales >= 0, opacities in [0, 1]
    except ValueError as e:
        raise ValueError(f"cannot write {path}: {e}") from e
    n = len(g)
    k = g.sh.shape[1]
    names = ply_property_names(g.sh_degree)
    extra = dict(extra or {})
    for nm, v in extra.items():
        if nm in names or v.shape != (n,):
            raise ValueError(f"extra PLY property {nm!r}: needs a new name and shape ({n},), got "
                             f"{tuple(v.shape)}")
    sh = _np64(g.sh)  # (N, K, 3)
    op = np.clip(_np64(g.opacities), _OPACITY_EPS, 1.0 - _OPACITY_EPS)
    cols = [
        _np64(g.means),
        np.zeros((n, 3)),
        sh[:, 0, :],
        sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1)),  # channel-major, as the reference
        (np.log(op) - np.log1p(-op))[:, None],
        np.log(np.maximum(_np64(g.scales), _SCALE_MIN)),
        _np64(g.quats),
        *[_np64(v)[:, None] for v in extra.values()],
    ]
    names = names + list(extra)
    data = np.concatenate(cols, axis=1).astype("<f4")
    assert data.shape[1] == len(names)
    vertex = np.empty(n, dtype=[(nm, "<f4") for nm in names])
    for i, nm in enumerate(names):
        vertex[nm] = data[:, i]
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=text, byte_order="<")
    path = Path(path)
    with atomic_path(path) as tmp:
        ply.write(str(tmp))
    return path


def read_confidence(path: str | Path) -> torch.Tensor | None:
    """The per-Gaussian ``confidence`` a voxeltto scene.ply stores (float32), None without it."""
    raw = read_ply_raw(path)
    if "confidence" not in raw:
        return None
    c = raw["confidence"]
    if not np.isfinite(c).all():
        raise InputError(f"{path}: {int((~np.isfinite(c)).sum())} non-finite confidence value(s)")
    return torch.from_numpy(c.astype(np.float32))


def read_ply_raw(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY file as float64 arrays keyed by name (no activation)."""
    path = Path(path)
    if not path.is_file():
        raise InputNotFoundError(f"PLY file {path} does not exist")
    with open(path, "rb") as f:
        head = f.read(4096)
    if not head.startswith(b"ply"):
        raise InputError(f"{path} is not a readable PLY file: it does not start with 'ply'; pass a 3DGS .ply")
    end = head.find(b"end_header")
    if end >= 0 and any(b > 127 for b in head[:end]):
        raise InputError(f"{path} is not a readable PLY file: its header holds non-text bytes (corrupted?)")
    try:
        ply = PlyData.read(str(path))
    except Exception as e:
        raise InputError(f"{path} is not a readable PLY file: {e}") from e
    if "vertex" not in ply:
        raise InputError(f"{path} has no 'vertex' element")
    v = ply["vertex"].data
    return {nm: np.asarray(v[nm], dtype=np.float64) for nm in v.dtype.names}


# a log-scale above this (a size of e^30 ~ 1e13 scene units) is not a Gaussian of a scene but a
# broken value: its squared scale, the covariance, would overflow float32 a few steps later. (Tiny
# scales are harmless: such a Gaussian covers no pixel.)
MAX_LOG_SCALE = 30.0


def read_ply(path: str | Path, *, dtype: torch.dtype = torch.float32, device=None) -> Gaussians:
    """Read a reference-layout 3DGS PLY into activated :class:`Gaussians`.

    The SH degree follows from the number of ``f_rest_*`` properties; the normals are optional.
    Raises :class:`InputError` naming the file for missing properties, a wrong ``f_rest`` count,
    non-finite values or log-scales above :data:`MAX_LOG_SCALE`.
    """
    path = Path(path)
    raw = read_ply_raw(path)
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [nm for nm in required if nm not in raw]
    if missing:
        raise InputError(f"{path} is not a 3DGS PLY: missing properties {missing}")
    n_rest = sum(1 for nm in raw if nm.startswith("f_rest_"))
    if n_rest % 3 or (n_rest // 3 + 1) not in (1, 4, 9, 16):
        raise InputError(f"{path}: {n_rest} f_rest_* properties is not 3 * ((d+1)^2 - 1) for d in 0..3")
    rest_names = [f"f_rest_{i}" for i in range(n_rest)]
    if any(nm not in raw for nm in rest_names):
        raise InputError(f"{path}: f_rest_* properties are not numbered 0..{n_rest - 1}")
    k = n_rest // 3 + 1
    n = len(raw["x"])

    def stack(names):
        return np.stack([raw[nm] for nm in names], axis=1) if names else np.zeros((n, 0))

    means = stack(["x", "y", "z"])
    dc = stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    rest = stack(rest_names).reshape(n, 3, k - 1).transpose(0, 2, 1)  # back to (N, K-1, 3)
    sh = np.concatenate([dc[:, None, :], rest], axis=1)
    logit = raw["opacity"]
    log_scale = stack(["scale_0", "scale_1", "scale_2"])
    quats = stack(["rot_0", "rot_1", "rot_2", "rot_3"])
    for name, a in (("positions", means), ("SH", sh), ("opacity", logit), ("scales", log_scale),
                    ("rotations", quats)):
        if not np.isfinite(a).all():
            raise InputError(f"{path}: {int((~np.isfinite(a)).sum())} non-finite {name} value(s)")
    wild = log_scale.max(axis=1) > MAX_LOG_SCALE
    if wild.any():
        raise InputError(f"{path}: {int(wild.sum())} of {n} Gaussians have log-scales above "
                         f"{MAX_LOG_SCALE:g} (up to {float(log_scale.max()):.3g}: sizes e^{MAX_LOG_SCALE:g}"
                         " and more, whose covariances overflow); the file is not a usable 3DGS scene")
    with np.errstate(over="ignore"):  # a logit below -709: exp overflows to inf, the opacity is 0
        opac = 1.0 / (1.0 + np.exp(-logit))

    def t(a):
        return torch.from_numpy(np.ascontiguousarray(a)).to(dtype=dtype, device=device)

    return Gaussians(t(means), t(quats), t(np.exp(log_scale)), t(opac), t(sh))
