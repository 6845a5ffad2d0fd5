"""Procedural 2-D textures evaluated on surface coordinates (metres), for the procedural scenes.

Each texture is a pure function of the surface point, so every view sees the same colour at the
same point (what photometric reprojection needs). Kinds: checker, stripes, noise (value-noise
fBm), gradient (triangle wave) and patch (a random colour tile, bilinear, wrapped).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from voxeltto.core.errors import InputError

__all__ = ["TEXTURE_KINDS", "random_texture", "eval_texture", "value_noise"]

TEXTURE_KINDS = ("checker", "stripes", "noise", "gradient", "patch")
_MASK32 = 0xFFFFFFFF


def _hash2(ix: Tensor, iy: Tensor, seed: int) -> Tensor:
    """Integer lattice hash -> float in [0, 1). ix, iy: int64 tensors of one shape."""
    h = (ix * 374761393 + iy * 668265263 + seed * 1442695041) & _MASK32
    h = ((h ^ (h >> 13)) * 1274126177) & _MASK32
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF).to(torch.float32) / float(1 << 24)


def value_noise(uv: Tensor, seed: int, octaves: int = 3) -> Tensor:
    """Smooth value-noise fBm of (M, 2) coordinates (one lattice cell = 1 unit) -> (M,) in [0, 1]."""
    out = torch.zeros(uv.shape[0], dtype=torch.float32, device=uv.device)
    amp, norm, freq = 1.0, 0.0, 1.0
    for o in range(octaves):
        p = uv * freq
        i = torch.floor(p)
        f = p - i
        i = i.to(torch.int64)
        s = f * f * (3.0 - 2.0 * f)  # smoothstep: C1 across cells
        ix, iy = i[:, 0], i[:, 1]
        n00 = _hash2(ix, iy, seed + o)
        n10 = _hash2(ix + 1, iy, seed + o)
        n01 = _hash2(ix, iy + 1, seed + o)
        n11 = _hash2(ix + 1, iy + 1, seed + o)
        a = n00 + (n10 - n00) * s[:, 0]
        b = n01 + (n11 - n01) * s[:, 0]
        out = out + amp * (a + (b - a) * s[:, 1])
        norm += amp
        amp *= 0.5
        freq *= 2.0
    return out / norm


def _rand_color(rng: np.random.Generator) -> list[float]:
    # HSV-ish: random hue, moderate saturation, value away from 0 so shading stays visible
    h = rng.uniform(0, 1)
    s = rng.uniform(0.2, 0.9)
    v = rng.uniform(0.35, 0.95)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return [float(c) for c in rgb]


def random_texture(rng: np.random.Generator, kind: str | None = None, scale: float = 1.0) -> dict[str, Any]:
    """A random texture spec (plain JSON-able dict). ``scale`` is the typical feature size in metres."""
    kind = kind or str(rng.choice(TEXTURE_KINDS))
    if kind not in TEXTURE_KINDS:
        raise InputError(f"unknown texture kind {kind!r}; expected one of {TEXTURE_KINDS}")
    spec: dict[str, Any] = {
        "kind": kind,
        "c1": _rand_color(rng),
        "c2": _rand_color(rng),
        "scale": float(scale * rng.uniform(0.5, 1.5)),
        "angle": float(rng.uniform(0, math.pi)),
        "seed": int(rng.integers(0, 2**31 - 1)),
        "detail": float(rng.uniform(0.1, 0.35)),
    }
    if kind == "patch":
        # a small random tile of colour blobs, the stand-in for "image patches"
        t = 8
        base = rng.uniform(0.15, 0.95, size=(t, t, 3))
        spec["tile"] = base.round(4).tolist()
    return spec


def eval_texture(spec: dict[str, Any], uv: Tensor) -> Tensor:
    """Albedo (M, 3) in [0, 1] of texture ``spec`` at surface coordinates uv (M, 2) metres."""
    c1 = torch.tensor(spec["c1"], dtype=torch.float32, device=uv.device)
    c2 = torch.tensor(spec["c2"], dtype=torch.float32, device=uv.device)
    s = float(spec["scale"])
    ca, sa = math.cos(spec["angle"]), math.sin(spec["angle"])
    rot = torch.stack([uv[:, 0] * ca + uv[:, 1] * sa, -uv[:, 0] * sa + uv[:, 1] * ca], dim=-1) / s
    kind = spec["kind"]
    if kind == "checker":
        w = ((torch.floor(rot[:, 0]) + torch.floor(rot[:, 1])) % 2.0)[:, None]
    elif kind == "stripes":
        w = (torch.floor(rot[:, 0] * 2.0) % 2.0)[:, None]
    elif kind == "noise":
        w = value_noise(rot * 2.0, spec["seed"], octaves=4)[:, None]
        w = ((w - 0.5) * 2.0 + 0.5).clamp(0.0, 1.0)
    elif kind == "gradient":
        x = rot[:, 0] * 0.5
        w = (1.0 - (2.0 * (x - torch.floor(x)) - 1.0).abs())[:, None]  # triangle wave, no seams
    elif kind == "patch":
        tile = torch.tensor(spec["tile"], dtype=torch.float32, device=uv.device)  # (T, T, 3)
        t = tile.shape[0]
        p = rot * t / 2.0
        i0 = torch.floor(p)
        f = p - i0
        i0 = i0.to(torch.int64)
        x0, y0 = i0[:, 0] % t, i0[:, 1] % t
        x1, y1 = (x0 + 1) % t, (y0 + 1) % t
        fx, fy = f[:, :1], f[:, 1:]
        col = (
            tile[y0, x0] * (1 - fx) * (1 - fy)
            + tile[y0, x1] * fx * (1 - fy)
            + tile[y1, x0] * (1 - fx) * fy
            + tile[y1, x1] * fx * fy
        )
        return _detail(spec, uv, col)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    return _detail(spec, uv, c1 * (1.0 - w) + c2 * w)


def _detail(spec: dict[str, Any], uv: Tensor, col: Tensor) -> Tensor:
    # fine multiplicative noise everywhere: flat regions still carry photometric signal
    d = float(spec.get("detail", 0.0))
    if d > 0:
        n = value_noise(uv * (4.0 / max(float(spec["scale"]), 1e-3)), spec["seed"] + 101, octaves=2)
        col = col * (1.0 - d + 2.0 * d * n[:, None])
    return col.clamp(0.0, 1.0)
