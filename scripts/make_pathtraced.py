"""A held-out evaluation set of path-traced scenes (Mitsuba 3), never used for training.

Three scene kinds, each drawn from a seeded numpy RNG (a different distribution from the training
generator :mod:`voxeltto.data.procedural`: other textures, other layouts, global illumination):

* ``room``: a closed box room (textured floor, walls, ceiling), a ceiling area light and sometimes a
  window-like area light, furniture (tables, cabinets, sofas, stools, balls, rugs, paintings) with
  diffuse, plastic and rough-conductor materials; the camera sweeps an arc inside the room, looking
  at its middle.
* ``object``: a few objects on a textured ground with a mat, lit by a constant environment and an
  area light; the camera orbits them.
* ``outdoor``: a street between box buildings (facade textures), trees, lamp posts and cylinders,
  under a gradient sky (an importance-sampled ``envmap`` built here: blue zenith, pale horizon, a
  glow around the sun) and a ``directional`` sun; the camera walks down the street. (Mitsuba's
  ``sunsky`` works in 3.9.1, with its own z-up frame, but was ~3.5 dB noisier at equal spp.)

Path tracing: ``path`` integrator, max depth 5, rough coatings and conductors only (a smooth
coating makes caustic paths that next-event estimation cannot reach: fireflies), ``multijitter``
sampler (+2.5 to 7 dB over ``independent`` at equal spp), box pixel filter, one render thread
(``drjit.set_thread_count``). The RGB spp per kind (:data:`DEFAULT_SPP`) fit the whole default set
in about 24 minutes on one core; each scene's noise floor (PSNR between two renders of view 1
with different seeds) is measured and stored.

Per scene ``<kind>_<k>`` under ``--out``: ``views.safetensors`` (a :class:`voxeltto.data.views.Views`
with all views, depths and meta; even views are the inputs, odd ones the held-out test views),
``images/frame_XXXXX.png`` and ``cameras.json`` for the input views only
(``voxeltto reconstruct --images <scene>/images --cameras <scene>/cameras.json --out ...``), and
``index.json`` beside the scenes.

Conventions (verified numerically by ``tests/test_pathtraced.py`` and by :func:`self_check`):
OpenCV cameras (x right, y down, z forward), world-to-camera ``w2c``, pixel ``K`` with pixel centres
at +0.5; Mitsuba's camera frame is OpenCV's turned 180 degrees about z (x left, y up, z forward), so
``to_world = inv(w2c) @ diag(-1, -1, 1, 1)``; Mitsuba's ``principal_point_offset_x/y`` is
``-(cx - W/2) / W`` and ``-(cy - H/2) / H``; ``fov`` is the horizontal angle
``2 atan(W / (2 fx))`` (square pixels). Colours: linear radiance times a per-scene exposure, clipped to
[0, 1] and encoded with the sRGB curve (IEC 61966-2-1, what Mitsuba's ``Bitmap.convert(...,
srgb_gamma=True)`` does). Depth: Mitsuba's ``aov`` ``depth`` is the ray distance measured from the
camera's near-clip point, rendered with one sample at each pixel centre (``stratified`` sampler
without jitter, ``box`` filter), converted here to camera z (metres, 0 = no surface, the sky).

    .venv/bin/python scripts/make_pathtraced.py --out data/pathtraced --per-kind 3
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from voxeltto.core import look_at_w2c
from voxeltto.metrics import psnr

GENERATOR = "voxeltto-pathtraced"
GENERATOR_VERSION = 1
KINDS = ("room", "object", "outdoor")
DEFAULT_SEED_BASE = 7_000_000
FOCAL_FRACTION = 0.9  # fx = fy = 0.9 * width (horizontal FoV 58.1 degrees); principal point centred
NEAR_CLIP = 0.01
FAR_CLIP = 10_000.0
MAX_DEPTH = 5  # Mitsuba's path depth: emission + direct light + 3 indirect bounces
DEFAULT_SPP = {"room": 49, "object": 36, "outdoor": 64}  # ~35 dB noise floor or better, ~24 min in all
TARGET_MEAN = 0.45  # mean sRGB value the per-scene exposure aims at
VARIANT = "scalar_rgb"  # the LLVM variants need a newer LLVM than this machine has

__all__ = [
    "GENERATOR",
    "GENERATOR_VERSION",
    "KINDS",
    "setup_mitsuba",
    "scene_seed",
    "make_scene_spec",
    "make_cameras",
    "load_scene",
    "to_world_from_w2c",
    "make_sensor",
    "render_linear",
    "render_depth",
    "linear_to_srgb",
    "choose_exposure",
    "render_scene",
    "self_check",
    "main",
]


# --------------------------------------------------------------------------------------------
# Mitsuba set-up
# --------------------------------------------------------------------------------------------
def setup_mitsuba(threads: int = 1):
    """Import Mitsuba with the ``scalar_rgb`` variant and ``threads`` render threads; returns ``mi``.

    ``drjit.set_thread_count`` sizes the pool Mitsuba's block renderer runs on (1: the calling
    thread alone renders; checked with ``ps -L``: no ``nt [k]`` worker takes CPU time).
    """
    import drjit as dr
    import mitsuba as mi

    if mi.variant() != VARIANT:
        mi.set_variant(VARIANT)
    dr.set_thread_count(int(threads))
    return mi


def scene_seed(kind: str, k: int, base: int = DEFAULT_SEED_BASE) -> int:
    """The seed of scene ``k`` of ``kind``: base + 1000 * kind index + k."""
    return int(base) + 1000 * KINDS.index(kind) + int(k)


# --------------------------------------------------------------------------------------------
# textures (numpy, tileable, built in sRGB and returned as linear RGB float32 (n, n, 3))
# --------------------------------------------------------------------------------------------
def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear RGB -> sRGB-encoded [0, 1]: clip to [0, 1], then the IEC 61966-2-1 curve."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def _noise(rng: np.random.Generator, n: int, cells: int) -> np.ndarray:
    """Tileable smooth value noise in [0, 1] on an (n, n) grid with ``cells`` lattice cells."""
    cells = max(1, min(int(cells), n))
    g = rng.random((cells, cells))
    x = np.arange(n) * cells / n
    i0 = np.floor(x).astype(int) % cells
    i1 = (i0 + 1) % cells
    f = x - np.floor(x)
    f = f * f * (3.0 - 2.0 * f)
    fy, fx = f[:, None], f[None, :]
    top = g[i0][:, i0] * (1 - fx) + g[i0][:, i1] * fx
    bot = g[i1][:, i0] * (1 - fx) + g[i1][:, i1] * fx
    return top * (1 - fy) + bot * fy


def _fbm(rng: np.random.Generator, n: int, base: int = 4, octaves: int = 5, gain: float = 0.5) -> np.ndarray:
    """Tileable fractal noise, zero mean, roughly unit range."""
    out = np.zeros((n, n))
    amp, tot = 1.0, 0.0
    for o in range(octaves):
        out += amp * (_noise(rng, n, base * 2**o) - 0.5)
        tot += amp
        amp *= gain
    return out / tot * 2.0


def _jitter(rng: np.random.Generator, rgb, amount: float) -> np.ndarray:
    return np.clip(np.asarray(rgb, float) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def _finish(img: np.ndarray) -> np.ndarray:
    """sRGB image -> linear albedo, capped below 0.9 (no perfectly white walls)."""
    return (_srgb_to_linear(np.clip(img, 0.0, 1.0)) * 0.9).astype(np.float32)


_WOODS = [(0.72, 0.52, 0.32), (0.55, 0.35, 0.2), (0.38, 0.22, 0.12), (0.8, 0.65, 0.45), (0.6, 0.3, 0.18)]


def tex_wood(rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """Planks along u with warped grain, per-plank tone and dark joints."""
    base = np.array(_pick(rng, _WOODS))
    planks = int(rng.integers(3, 7))
    v = (np.arange(n) + 0.5) / n
    u = (np.arange(n) + 0.5) / n
    idx = np.floor(v * planks).astype(int)
    tone = 1.0 + rng.uniform(-0.18, 0.18, planks)[idx][:, None]
    offs = rng.uniform(0, 1, planks)[idx][:, None]
    warp = _fbm(rng, n, base=2, octaves=4)
    freq = rng.uniform(18, 40)
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (freq * (v[:, None] * planks + 0.25 * warp) + 3.0 * offs))
    grain = grain**3
    img = base[None, None] * (tone * (0.82 + 0.22 * grain))[..., None]
    img *= (1.0 + 0.1 * _fbm(rng, n, base=16, octaves=3))[..., None]
    joint = np.abs((v * planks) % 1.0 - 0.0) < 0.012 * planks
    img[joint] *= 0.45
    # plank ends: one cut per plank at a random u
    cut = rng.uniform(0, 1, planks)[idx][:, None]
    img[(np.abs(u[None, :] - cut) < 0.004) & np.ones((n, 1), bool)] *= 0.5
    return _finish(img)


def tex_tiles(rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """Square tiles with grout, per-tile colour jitter, optionally two alternating colours."""
    palette = [(0.9, 0.88, 0.82), (0.75, 0.42, 0.3), (0.55, 0.62, 0.7), (0.3, 0.32, 0.35), (0.85, 0.8, 0.6)]
    a = np.array(_pick(rng, palette))
    b = np.array(_pick(rng, palette)) if rng.random() < 0.5 else a
    k = int(rng.integers(2, 6))
    y, x = np.mgrid[0:n, 0:n] + 0.5
    ty, tx = np.floor(y / n * k).astype(int), np.floor(x / n * k).astype(int)
    col = np.where(((ty + tx) % 2 == 0)[..., None], a, b)
    jit = rng.uniform(-0.08, 0.08, (k, k))[ty, tx]
    img = col * (1.0 + jit)[..., None] * (1.0 + 0.06 * _fbm(rng, n, base=8))[..., None]
    fy, fx = (y / n * k) % 1.0, (x / n * k) % 1.0
    gw = rng.uniform(0.02, 0.05)
    grout = (np.minimum(fy, 1 - fy) < gw) | (np.minimum(fx, 1 - fx) < gw)
    img[grout] = np.array(_pick(rng, [(0.6, 0.6, 0.58), (0.25, 0.25, 0.25), (0.85, 0.85, 0.82)]))
    return _finish(img)


def tex_plaster(rng: np.random.Generator, n: int = 128) -> np.ndarray:
    """A pale wall colour with soft blotches."""
    palette = [(0.88, 0.86, 0.8), (0.8, 0.84, 0.88), (0.9, 0.82, 0.72), (0.78, 0.85, 0.76), (0.92, 0.9, 0.9)]
    c = _jitter(rng, _pick(rng, palette), 0.06)
    img = c[None, None] * (1.0 + 0.07 * _fbm(rng, n, base=3, octaves=5))[..., None]
    return _finish(img)


def tex_wallpaper(rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """Vertical stripes (u) of two colours with a thin accent line."""
    a = _jitter(rng, _pick(rng, [(0.85, 0.8, 0.7), (0.7, 0.78, 0.82), (0.82, 0.72, 0.75)]), 0.05)
    b = a * rng.uniform(0.75, 0.9)
    k = int(rng.integers(3, 9))
    u = (np.arange(n) + 0.5) / n
    f = (u * k) % 1.0
    row = np.where((f < 0.5)[:, None], a, b)
    row[np.abs(f - 0.5) < 0.02] = _jitter(rng, (0.6, 0.45, 0.3), 0.2)
    img = np.broadcast_to(row[None], (n, n, 3)).copy()
    img *= (1.0 + 0.04 * _fbm(rng, n, base=8, octaves=3))[..., None]
    return _finish(img)


def tex_brick(rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """Running-bond bricks with mortar; rows along v."""
    base = _jitter(
        rng, _pick(rng, [(0.62, 0.3, 0.22), (0.7, 0.5, 0.35), (0.5, 0.28, 0.25), (0.75, 0.7, 0.6)]), 0.08
    )
    rows, cols = int(rng.integers(6, 12)), int(rng.integers(3, 6))
    y, x = np.mgrid[0:n, 0:n] + 0.5
    r = np.floor(y / n * rows).astype(int)
    xs = x / n * cols + 0.5 * (r % 2)
    c = np.floor(xs).astype(int) % cols
    tone = rng.uniform(-0.15, 0.15, (rows, cols))[r, c]
    img = base * (1.0 + tone)[..., None] * (1.0 + 0.1 * _fbm(rng, n, base=16, octaves=3))[..., None]
    fy, fx = (y / n * rows) % 1.0, xs % 1.0
    mortar = (np.minimum(fy, 1 - fy) < 0.08) | (np.minimum(fx, 1 - fx) < 0.03)
    img[mortar] = _jitter(rng, (0.78, 0.76, 0.72), 0.05)
    return _finish(img)


def tex_fabric(rng: np.random.Generator, n: int = 128) -> np.ndarray:
    """A woven pattern in a saturated colour, sometimes with a plaid."""
    c = _jitter(
        rng,
        _pick(
            rng, [(0.6, 0.15, 0.15), (0.2, 0.3, 0.6), (0.25, 0.5, 0.3), (0.7, 0.6, 0.3), (0.45, 0.45, 0.5)]
        ),
        0.1,
    )
    y, x = np.mgrid[0:n, 0:n] + 0.5
    f = int(rng.integers(24, 48))
    weave = 0.5 + 0.5 * np.sin(2 * np.pi * x / n * f) * np.sin(2 * np.pi * y / n * f)
    img = c * (0.85 + 0.2 * weave)[..., None]
    if rng.random() < 0.5:
        k = int(rng.integers(2, 5))
        band = ((x / n * k) % 1.0 < 0.15) | ((y / n * k) % 1.0 < 0.15)
        img[band] = img[band] * 0.5 + 0.5 * _jitter(rng, (0.9, 0.85, 0.7), 0.1)
    return _finish(img)


def tex_marble(rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """Light stone with dark veins."""
    c = _jitter(rng, _pick(rng, [(0.9, 0.9, 0.88), (0.85, 0.8, 0.75), (0.35, 0.35, 0.38)]), 0.05)
    y, x = np.mgrid[0:n, 0:n] / n
    t = _fbm(rng, n, base=2, octaves=6)
    k = int(rng.integers(1, 4))
    veins = np.abs(np.sin(2 * np.pi * (k * (x + y) + 1.5 * t))) ** 0.3
    dark = np.array([0.3, 0.3, 0.32]) if c.mean() > 0.5 else np.array([0.85, 0.85, 0.85])
    img = c * veins[..., None] + dark * (1 - veins[..., None])
    return _finish(img)


def tex_painting(rng: np.random.Generator, n: int = 128) -> np.ndarray:
    """An abstract picture: coloured discs and bars on a tinted ground, with a frame."""
    img = np.ones((n, n, 3)) * rng.uniform(0.3, 0.9, 3)
    y, x = np.mgrid[0:n, 0:n] + 0.5
    for _ in range(int(rng.integers(3, 8))):
        col = rng.uniform(0.05, 0.95, 3)
        if rng.random() < 0.5:
            cy, cx, r = rng.uniform(0, n, 2).tolist() + [rng.uniform(0.05, 0.3) * n]
            img[(y - cy) ** 2 + (x - cx) ** 2 < r * r] = col
        else:
            y0, x0 = rng.uniform(0, n, 2)
            h, w = rng.uniform(0.05, 0.5, 2) * n
            img[(y >= y0) & (y < y0 + h) & (x >= x0) & (x < x0 + w)] = col
    m = int(0.06 * n)
    img[:m], img[-m:], img[:, :m], img[:, -m:] = 0.15, 0.15, 0.15, 0.15
    return _finish(img)


def tex_ground(rng: np.random.Generator, kind: str, n: int = 256) -> np.ndarray:
    """Outdoor ground: grass, gravel, asphalt or paving stones."""
    y, x = np.mgrid[0:n, 0:n] + 0.5
    if kind == "grass":
        c = _jitter(rng, (0.3, 0.45, 0.18), 0.1)
        img = c * (1.0 + 0.35 * _fbm(rng, n, base=4, octaves=6))[..., None]
        img[..., 1] *= 1.0 + 0.1 * _fbm(rng, n, base=64, octaves=2)
    elif kind == "gravel":
        c = _jitter(rng, (0.6, 0.57, 0.52), 0.06)
        img = c * (1.0 + 0.25 * _fbm(rng, n, base=32, octaves=3))[..., None]
    elif kind == "asphalt":
        c = _jitter(rng, (0.28, 0.28, 0.3), 0.05)
        img = c * (1.0 + 0.3 * _fbm(rng, n, base=32, octaves=3))[..., None]
    else:  # paving
        c = _jitter(rng, (0.62, 0.58, 0.55), 0.08)
        k = int(rng.integers(4, 8))
        r = np.floor(y / n * k).astype(int)
        xs = x / n * k + 0.5 * (r % 2)
        tone = rng.uniform(-0.12, 0.12, (k, k + 1))[r, np.floor(xs).astype(int) % (k + 1)]
        img = c * (1.0 + tone)[..., None] * (1.0 + 0.1 * _fbm(rng, n, base=16, octaves=3))[..., None]
        fy, fx = (y / n * k) % 1.0, xs % 1.0
        img[(np.minimum(fy, 1 - fy) < 0.04) | (np.minimum(fx, 1 - fx) < 0.04)] *= 0.55
    return _finish(img)


def tex_street(rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """Asphalt with a dashed centre line (u across the street, v along one dash period)."""
    c = _jitter(rng, (0.25, 0.25, 0.27), 0.05)
    img = c * (1.0 + 0.3 * _fbm(rng, n, base=32, octaves=3))[..., None]
    y, x = np.mgrid[0:n, 0:n] + 0.5
    line = (np.abs(x / n - 0.5) < 0.012) & (y / n < 0.5)
    edge = np.abs(x / n - 0.5) > 0.47
    img[line | edge] = (0.85, 0.82, 0.7) if rng.random() < 0.5 else (0.88, 0.88, 0.88)
    return _finish(img)


def tex_facade(rng: np.random.Generator, n: int = 128) -> np.ndarray:
    """One window bay (u) of one storey (v): a wall colour with a framed window."""
    wall = _pick(rng, [tex_plaster, tex_brick])(rng, n)
    img = linear_to_srgb(wall / 0.9)
    y, x = np.mgrid[0:n, 0:n] / n
    wx, wy0, wy1 = rng.uniform(0.15, 0.3), rng.uniform(0.2, 0.35), rng.uniform(0.75, 0.85)
    frame = (np.abs(x - 0.5) < 0.5 - wx + 0.04) & (y > wy0 - 0.04) & (y < wy1 + 0.04)
    glass = (np.abs(x - 0.5) < 0.5 - wx) & (y > wy0) & (y < wy1)
    img[frame] = _jitter(rng, _pick(rng, [(0.9, 0.9, 0.88), (0.2, 0.2, 0.22), (0.5, 0.35, 0.25)]), 0.05)
    gcol = _jitter(rng, (0.25, 0.32, 0.4), 0.15)
    img[glass] = gcol * (1.0 + 0.3 * (y[glass] - wy0))[..., None]
    img[glass & (np.abs(x - 0.5) < 0.012)] = img[frame][0]
    return _finish(img)


def tex_foliage(rng: np.random.Generator, n: int = 128) -> np.ndarray:
    c = _jitter(rng, _pick(rng, [(0.2, 0.4, 0.15), (0.3, 0.45, 0.12), (0.25, 0.35, 0.2)]), 0.1)
    img = c * (1.0 + 0.5 * _fbm(rng, n, base=8, octaves=4))[..., None]
    return _finish(img)


def tex_bark(rng: np.random.Generator, n: int = 64) -> np.ndarray:
    c = _jitter(rng, (0.35, 0.25, 0.18), 0.1)
    u = (np.arange(n) + 0.5) / n
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * 8 * u[None, :] + 2.0 * _fbm(rng, n, base=2, octaves=3))
    img = c * (0.7 + 0.4 * stripes)[..., None]
    return _finish(img)


def tex_solid(rng: np.random.Generator, rgb=None, n: int = 16) -> np.ndarray:
    """A plain colour with faint noise (painted objects, plastics)."""
    c = np.asarray(rgb, float) if rgb is not None else rng.uniform(0.1, 0.9, 3)
    img = c[None, None] * (1.0 + 0.03 * _fbm(rng, n, base=2, octaves=2))[..., None]
    return _finish(img)


# --------------------------------------------------------------------------------------------
# materials and shapes as Mitsuba dicts (numpy arrays for textures; load_scene converts them)
# --------------------------------------------------------------------------------------------
def _tex(img: np.ndarray, su: float = 1.0, sv: float = 1.0) -> dict:
    return {"type": "bitmap", "bitmap": img, "raw": True, "wrap_mode": "repeat", "to_uv": ("scale", [su, sv])}


def _diffuse(img: np.ndarray, su: float = 1.0, sv: float = 1.0) -> dict:
    return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": _tex(img, su, sv)}}


def _plastic(rng: np.random.Generator, img: np.ndarray, su: float = 1.0, sv: float = 1.0) -> dict:
    # rough coatings only: a smooth one makes caustic paths (diffuse -> specular -> light) that
    # next-event estimation cannot reach, i.e. fireflies
    return {
        "type": "roughplastic",
        "distribution": "ggx",
        "alpha": float(rng.uniform(0.1, 0.3)),
        "diffuse_reflectance": _tex(img, su, sv),
        "int_ior": 1.49,
        "nonlinear": True,
    }


def _metal(rng: np.random.Generator) -> dict:
    return {
        "type": "roughconductor",
        "material": str(_pick(rng, ["Al", "Cu", "Au", "Cr", "Ag"])),
        "distribution": "ggx",
        "alpha": float(rng.uniform(0.15, 0.4)),
    }


class _Material:
    """A material family: ``make(su, sv)`` -> BSDF dict with the texture repeated su x sv times."""

    def __init__(
        self, kind: str, img: np.ndarray | None = None, period: float = 1.0, extra: dict | None = None
    ):
        self.kind, self.img, self.period, self.extra = kind, img, float(period), extra or {}

    def make(self, len_u: float, len_v: float) -> dict:
        su, sv = max(len_u / self.period, 1e-3), max(len_v / self.period, 1e-3)
        if self.kind == "diffuse":
            return _diffuse(self.img, su, sv)
        if self.kind == "metal":
            return dict(self.extra)
        bsdf = {k: v for k, v in self.extra.items() if k != "diffuse_reflectance"}
        bsdf["diffuse_reflectance"] = _tex(self.img, su, sv)
        return bsdf


def _mat_diffuse(img: np.ndarray, period: float) -> _Material:
    return _Material("diffuse", img, period)


def _mat_plastic(rng: np.random.Generator, img: np.ndarray, period: float) -> _Material:
    return _Material("plastic", img, period, extra=_plastic(rng, img))


def _mat_metal(rng: np.random.Generator) -> _Material:
    return _Material("metal", None, 1.0, extra=_metal(rng))


def _yaw_mat(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _quad(center, eu, ev, hu: float, hv: float, bsdf: dict, emitter: dict | None = None) -> dict:
    """Mitsuba rectangle with half extents (hu, hv) along unit axes eu, ev; normal eu x ev."""
    eu, ev = np.asarray(eu, float), np.asarray(ev, float)
    n = np.cross(eu, ev)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = eu * hu, ev * hv, n, np.asarray(center, float)
    d = {"type": "rectangle", "to_world": ("matrix", m.tolist()), "bsdf": bsdf}
    if emitter is not None:
        d["emitter"] = emitter
    return d


def _box(center, half, yaw: float, mat: _Material, bottom: bool = False) -> list[dict]:
    """A box of half extents ``half`` turned by ``yaw`` about +y, as outward-facing rectangles
    (texture scaled to each face's size; the bottom face only if asked)."""
    R = _yaw_mat(yaw)
    c = np.asarray(center, float)
    hx, hy, hz = (float(h) for h in half)
    ex, ey, ez = R[:, 0], R[:, 1], R[:, 2]
    faces = [
        (c + ex * hx, -ez, ey, hz, hy),
        (c - ex * hx, ez, ey, hz, hy),
        (c + ez * hz, ex, ey, hx, hy),
        (c - ez * hz, -ex, ey, hx, hy),
        (c + ey * hy, ex, -ez, hx, hz),
    ]
    if bottom:
        faces.append((c - ey * hy, ex, ez, hx, hz))
    return [_quad(p, u, v, a, b, mat.make(2 * a, 2 * b)) for p, u, v, a, b in faces]


def _cylinder(
    base, radius: float, height: float, mat: _Material, cap_mat: _Material | None = None
) -> list[dict]:
    """An upright capped cylinder standing on ``base`` (x, y, z)."""
    b = np.asarray(base, float)
    top = b + np.array([0.0, height, 0.0])
    out = [
        {
            "type": "cylinder",
            "p0": b.tolist(),
            "p1": top.tolist(),
            "radius": float(radius),
            "bsdf": mat.make(2 * math.pi * radius, height),
        }
    ]
    cap = (cap_mat or mat).make(2 * radius, 2 * radius)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = [radius, 0, 0], [0, 0, -radius], [0, 1, 0], top
    out.append({"type": "disk", "to_world": ("matrix", m.tolist()), "bsdf": cap})
    return out


def _sphere(center, radius: float, mat: _Material) -> list[dict]:
    return [
        {
            "type": "sphere",
            "center": [float(x) for x in center],
            "radius": float(radius),
            "bsdf": mat.make(2 * math.pi * radius, math.pi * radius),
        }
    ]


def _free(xz, r: float, placed: list[tuple[float, float, float]], margin: float = 0.08) -> bool:
    return all(math.hypot(xz[0] - px, xz[1] - pz) > r + pr + margin for px, pz, pr in placed)


def _object_material(rng: np.random.Generator, glossy: str | None = None) -> _Material:
    """A random material for a furniture piece / object: textured diffuse, plastic or metal."""
    choice = glossy or _pick(rng, ["diffuse", "diffuse", "diffuse", "plastic", "metal"])
    if choice == "metal":
        return _mat_metal(rng)
    tex = _pick(rng, [tex_wood, tex_fabric, tex_marble, tex_solid, tex_tiles])
    img = tex(rng)
    period = float(rng.uniform(0.3, 0.8))
    if choice == "plastic":
        return _mat_plastic(rng, tex_solid(rng) if rng.random() < 0.6 else img, period)
    return _mat_diffuse(img, period)


# --------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------
def _furniture(
    rng: np.random.Generator, what: str, xz, yaw: float, mats: dict
) -> tuple[list[dict], float, float]:
    """One piece at ``xz`` on the floor: (shapes, xz bounding radius, top height)."""
    x, z = xz
    R = _yaw_mat(yaw)
    shapes: list[dict] = []
    if what == "table":
        hw, hd = rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.5)
        h, t = rng.uniform(0.68, 0.78), rng.uniform(0.02, 0.035)
        top = mats["wood"]
        shapes += _box([x, h - t, z], [hw, t, hd], yaw, top, bottom=True)
        leg = mats["metal"] if rng.random() < 0.5 else top
        for sx in (-1, 1):
            for sz in (-1, 1):
                p = np.array([x, 0.0, z]) + R @ np.array([sx * (hw - 0.06), 0.0, sz * (hd - 0.06)])
                shapes += _box([p[0], (h - 2 * t) / 2, p[2]], [0.025, (h - 2 * t) / 2, 0.025], yaw, leg)
        return shapes, math.hypot(hw, hd), h
    if what == "cabinet":
        hw, hd, hh = rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.3), rng.uniform(0.25, 0.55)
        shapes += _box([x, hh, z], [hw, hh, hd], yaw, mats["cabinet"])
        return shapes, math.hypot(hw, hd), 2 * hh
    if what == "sofa":
        hw, hd = rng.uniform(0.6, 1.0), rng.uniform(0.35, 0.45)
        fab = mats["fabric"]
        shapes += _box([x, 0.22, z], [hw, 0.22, hd], yaw, fab)
        back = np.array([x, 0.0, z]) + R @ np.array([0.0, 0.0, -hd + 0.1])
        shapes += _box([back[0], 0.45, back[2]], [hw, 0.45, 0.1], yaw, fab)
        return shapes, math.hypot(hw, hd), 0.9
    if what == "stool":
        r, h = rng.uniform(0.15, 0.3), rng.uniform(0.4, 0.7)
        shapes += _cylinder([x, 0.0, z], r, h, mats["stool"])
        return shapes, r, h
    # ball
    r = rng.uniform(0.12, 0.3)
    shapes += _sphere([x, r, z], r, mats["ball"])
    return shapes, r, 2 * r


def _small_item(rng: np.random.Generator, p, mat: _Material) -> list[dict]:
    """A small object standing on the surface point ``p`` (vase, ball or box)."""
    what = _pick(rng, ["vase", "ball", "box"])
    if what == "vase":
        r, h = rng.uniform(0.05, 0.1), rng.uniform(0.15, 0.35)
        return _cylinder(p, r, h, mat)
    if what == "ball":
        r = rng.uniform(0.06, 0.12)
        return _sphere([p[0], p[1] + r, p[2]], r, mat)
    hh = rng.uniform(0.05, 0.12)
    return _box(
        [p[0], p[1] + hh, p[2]],
        [rng.uniform(0.06, 0.15), hh, rng.uniform(0.06, 0.15)],
        rng.uniform(0, 2 * math.pi),
        mat,
    )


def _room(rng: np.random.Generator) -> dict[str, Any]:
    W, D, H = rng.uniform(4.5, 7.0), rng.uniform(4.5, 7.0), rng.uniform(2.6, 3.2)
    hx, hz = W / 2, D / 2
    shapes: list[dict] = []
    floor = _mat_diffuse(_pick(rng, [tex_wood, tex_tiles, tex_marble])(rng, 256), rng.uniform(0.8, 2.0))
    wall_tex = [_pick(rng, [tex_plaster, tex_wallpaper, tex_brick])(rng) for _ in range(2)]
    walls = [_mat_diffuse(t, rng.uniform(0.8, 2.0)) for t in wall_tex]
    ceil = _mat_diffuse(tex_plaster(rng), 2.0)
    up = np.array([0.0, 1.0, 0.0])
    ex, ez = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    shapes.append(_quad([0, 0, 0], ex, -ez, hx, hz, floor.make(W, D)))  # normal +y
    shapes.append(_quad([0, H, 0], ex, ez, hx, hz, ceil.make(W, D)))  # normal -y
    # walls, normals inward; u along the wall, v up
    shapes.append(_quad([0, H / 2, -hz], ex, up, hx, H / 2, walls[0].make(W, H)))  # normal +z
    shapes.append(_quad([0, H / 2, hz], -ex, up, hx, H / 2, walls[0].make(W, H)))  # normal -z
    shapes.append(_quad([-hx, H / 2, 0], -ez, up, hz, H / 2, walls[1].make(D, H)))  # normal +x
    shapes.append(_quad([hx, H / 2, 0], ez, up, hz, H / 2, walls[1].make(D, H)))  # normal -x
    # ceiling light(s): rectangles just below the ceiling, emitting downwards
    white = np.array([1.0, 0.93, 0.82]) * rng.uniform(0.95, 1.05, 3)
    n_lights = int(rng.integers(1, 3))
    lights = []
    for i in range(n_lights):
        lx = rng.uniform(-hx / 3, hx / 3) if n_lights == 1 else (i - 0.5) * hx * 0.8
        lz = rng.uniform(-hz / 3, hz / 3)
        a, b = rng.uniform(0.4, 0.8), rng.uniform(0.4, 0.8)
        lights.append(
            _quad(
                [lx, H - 0.005, lz],
                ex,
                ez,
                a,
                b,
                {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.8}},
                {
                    "type": "area",
                    "radiance": {"type": "rgb", "value": (white * 3.0 / (n_lights * a * b)).tolist()},
                },
            )
        )
    shapes += lights
    window = None
    if rng.random() < 0.6:  # a window-like cool light panel on one wall
        wall = int(rng.integers(4))
        ww, wh, wy = rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.7), rng.uniform(1.3, 1.7)
        sky = (np.array([0.8, 0.9, 1.0]) * rng.uniform(4.0, 8.0)).tolist()
        glow = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.8}}
        em = {"type": "area", "radiance": {"type": "rgb", "value": sky}}
        off = 0.004
        if wall == 0:
            window = _quad(
                [rng.uniform(-hx + ww + 0.2, hx - ww - 0.2), wy, -hz + off], ex, up, ww, wh, glow, em
            )
        elif wall == 1:
            window = _quad(
                [rng.uniform(-hx + ww + 0.2, hx - ww - 0.2), wy, hz - off], -ex, up, ww, wh, glow, em
            )
        elif wall == 2:
            window = _quad(
                [-hx + off, wy, rng.uniform(-hz + ww + 0.2, hz - ww - 0.2)], -ez, up, ww, wh, glow, em
            )
        else:
            window = _quad(
                [hx - off, wy, rng.uniform(-hz + ww + 0.2, hz - ww - 0.2)], ez, up, ww, wh, glow, em
            )
        shapes.append(window)
    # paintings on walls
    for _ in range(int(rng.integers(1, 4))):
        wall = int(rng.integers(4))
        pw, ph, py = rng.uniform(0.25, 0.6), rng.uniform(0.2, 0.45), rng.uniform(1.3, H - 0.7)
        mat = _diffuse(tex_painting(rng), 1.0, 1.0)
        off = 0.01
        if wall == 0:
            shapes.append(_quad([rng.uniform(-hx + 1, hx - 1), py, -hz + off], ex, up, pw, ph, mat))
        elif wall == 1:
            shapes.append(_quad([rng.uniform(-hx + 1, hx - 1), py, hz - off], -ex, up, pw, ph, mat))
        elif wall == 2:
            shapes.append(_quad([-hx + off, py, rng.uniform(-hz + 1, hz - 1)], -ez, up, pw, ph, mat))
        else:
            shapes.append(_quad([hx - off, py, rng.uniform(-hz + 1, hz - 1)], ez, up, pw, ph, mat))
    # the camera sweeps an arc of the ellipse (rx, rz) around the middle
    rx, rz = hx - 0.75, hz - 0.75
    a0 = rng.uniform(0, 2 * math.pi)
    span = math.radians(rng.uniform(60, 100))
    mats = {
        "wood": _mat_diffuse(tex_wood(rng), rng.uniform(0.5, 1.0)),
        "cabinet": _object_material(rng, _pick(rng, ["diffuse", "plastic"])),
        "fabric": _mat_diffuse(tex_fabric(rng), rng.uniform(0.3, 0.6)),
        "stool": _object_material(rng),
        "ball": _object_material(rng, _pick(rng, ["plastic", "metal"])),
        "metal": _mat_metal(rng),
    }
    placed: list[tuple[float, float, float]] = []
    tops: list[tuple[np.ndarray, float, float]] = []  # table tops: (centre xz, radius, height)
    # a rug in the middle
    if rng.random() < 0.7:
        shapes.append(
            _quad(
                [rng.uniform(-0.3, 0.3), 0.003, rng.uniform(-0.3, 0.3)],
                ex,
                -ez,
                rng.uniform(0.8, 1.3),
                rng.uniform(0.6, 1.0),
                _diffuse(tex_fabric(rng), 3.0, 3.0),
            )
        )
    inner = 0.55  # furniture stays inside (0.55 rx, 0.55 rz) of the middle, clear of the camera arc
    kinds = ["table", "cabinet", "sofa", "stool", "ball", "ball", "stool", "table"]
    n_pieces = int(rng.integers(4, 8))
    for i in range(n_pieces):
        what = kinds[i] if i < 2 else _pick(rng, kinds)
        for _try in range(40):
            r = rng.uniform(0, 1) ** 0.5
            ang = rng.uniform(0, 2 * math.pi)
            xz = (inner * rx * r * math.cos(ang), inner * rz * r * math.sin(ang))
            yaw = rng.uniform(0, 2 * math.pi)
            sub = np.random.default_rng(rng.integers(2**63))
            pieces, rad, top = _furniture(sub, what, xz, yaw, mats)
            fits = (abs(xz[0]) + rad < inner * rx + 0.6) and (abs(xz[1]) + rad < inner * rz + 0.6)
            if fits and _free(xz, rad, placed):
                shapes += pieces
                placed.append((xz[0], xz[1], rad))
                if what == "table":
                    tops.append((np.array(xz), rad * 0.5, top))
                break
    # against the wall opposite the camera arc: a tall cabinet or shelf
    opp = a0 + math.pi
    wx, wz = math.cos(opp), math.sin(opp)
    if abs(wx) * hz > abs(wz) * hx:  # hits an x wall
        p = np.array([math.copysign(hx - 0.3, wx), 0.0, wz / abs(wx) * (hx - 0.3)])
        yaw = math.pi / 2
    else:
        p = np.array([wx / abs(wz) * (hz - 0.3), 0.0, math.copysign(hz - 0.3, wz)])
        yaw = 0.0
    p[0] = np.clip(p[0], -hx + 0.8, hx - 0.8)
    p[2] = np.clip(p[2], -hz + 0.8, hz - 0.8)
    hh = rng.uniform(0.8, 1.1)
    shapes += _box([p[0], hh, p[2]], [rng.uniform(0.4, 0.7), hh, 0.22], yaw, mats["cabinet"])
    for c, rad, h in tops:  # small items on the tables
        for _ in range(int(rng.integers(1, 3))):
            q = c + rng.uniform(-rad, rad, 2) * 0.8
            shapes += _small_item(rng, [q[0], h, q[1]], _object_material(rng))
    return {
        "shapes": shapes,
        "emitters": [],
        "camera": {
            "type": "arc",
            "center": [0.0, 0.0, 0.0],
            "radii": [rx, rz],
            "a0": a0,
            "span": span,
            "height": [1.3, 1.7],
            "target": [0.0, rng.uniform(0.6, 0.9), 0.0],
            "target_wander": 0.35 * min(rx, rz),
        },
        "info": {"room_size": [W, H, D], "n_lights": n_lights, "window": window is not None},
    }


def _object(rng: np.random.Generator) -> dict[str, Any]:
    shapes: list[dict] = []
    ground_img = _pick(
        rng,
        [
            lambda r: tex_ground(r, "grass"),
            lambda r: tex_ground(r, "gravel"),
            lambda r: tex_ground(r, "paving"),
            tex_wood,
            tex_tiles,
        ],
    )(rng)
    ground = _mat_diffuse(ground_img, rng.uniform(0.8, 2.0))
    ex, ez = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    shapes.append(_quad([0, 0, 0], ex, -ez, 20.0, 20.0, ground.make(40.0, 40.0)))
    if rng.random() < 0.7:  # a mat / table cloth under the objects
        shapes.append(
            _quad(
                [0, 0.003, 0],
                ex,
                -ez,
                rng.uniform(1.2, 1.8),
                rng.uniform(1.2, 1.8),
                _diffuse(_pick(rng, [tex_fabric, tex_tiles, tex_marble])(rng), 2.0, 2.0),
            )
        )
    placed: list[tuple[float, float, float]] = []
    # the main object at the middle
    main = _pick(rng, ["pedestal", "stack", "vase", "big_ball"])
    glossy_done = False
    if main == "pedestal":
        r, h = rng.uniform(0.25, 0.4), rng.uniform(0.4, 0.8)
        shapes += _cylinder([0, 0, 0], r, h, _object_material(rng, "diffuse"))
        rb = rng.uniform(0.2, 0.35)
        shapes += _sphere([0, h + rb, 0], rb, _object_material(rng, _pick(rng, ["plastic", "metal"])))
        glossy_done, rad, top = True, r, h + 2 * rb
    elif main == "stack":
        y, rad = 0.0, 0.0
        for _ in range(int(rng.integers(2, 4))):
            hw = rng.uniform(0.2, 0.45)
            hh = rng.uniform(0.12, 0.3)
            shapes += _box(
                [rng.uniform(-0.05, 0.05), y + hh, rng.uniform(-0.05, 0.05)],
                [hw, hh, hw * rng.uniform(0.6, 1.0)],
                rng.uniform(0, 2 * math.pi),
                _object_material(rng),
            )
            y += 2 * hh
            rad = max(rad, hw * 1.42)
        top = y
    elif main == "vase":
        r, h = rng.uniform(0.15, 0.3), rng.uniform(0.5, 1.0)
        shapes += _cylinder([0, 0, 0], r, h, _object_material(rng, "plastic"))
        shapes += _sphere([0, h, 0], r * 1.2, _object_material(rng, "plastic"))
        glossy_done, rad, top = True, r * 1.2, h + r * 1.2
    else:
        r = rng.uniform(0.35, 0.55)
        shapes += _sphere([0, r, 0], r, _object_material(rng, _pick(rng, ["plastic", "metal"])))
        glossy_done, rad, top = True, r, 2 * r
    placed.append((0.0, 0.0, rad))
    for i in range(int(rng.integers(1, 4))):
        for _try in range(30):
            d, ang = rng.uniform(rad + 0.3, 1.4), rng.uniform(0, 2 * math.pi)
            xz = (d * math.cos(ang), d * math.sin(ang))
            kind = _pick(rng, ["ball", "box", "cyl"])
            size = rng.uniform(0.1, 0.28)
            if _free(xz, size * 1.42, placed, 0.1):
                mat = _object_material(rng, None if (glossy_done or i > 0) else "plastic")
                if kind == "ball":
                    shapes += _sphere([xz[0], size, xz[1]], size, mat)
                elif kind == "box":
                    shapes += _box(
                        [xz[0], size, xz[1]],
                        [size, size, size * rng.uniform(0.5, 1.0)],
                        rng.uniform(0, 2 * math.pi),
                        mat,
                    )
                else:
                    shapes += _cylinder([xz[0], 0.0, xz[1]], size * 0.7, size * rng.uniform(1.5, 3.0), mat)
                placed.append((xz[0], xz[1], size * 1.42))
                break
    # lights: a tinted constant environment and one area light above, facing the objects
    env = (np.array([0.85, 0.9, 1.0]) * rng.uniform(0.9, 1.1, 3) * rng.uniform(0.5, 0.9)).tolist()
    el, az, dist = (
        rng.uniform(math.radians(40), math.radians(70)),
        rng.uniform(0, 2 * math.pi),
        rng.uniform(3.0, 4.5),
    )
    pos = dist * np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])
    n = -pos / np.linalg.norm(pos)
    eu = np.cross(n, [0.0, 1.0, 0.0])
    eu /= np.linalg.norm(eu)
    ev = np.cross(n, eu)  # eu x ev = n
    sz = rng.uniform(0.4, 0.8)
    warm = np.array([1.0, 0.92, 0.8]) * rng.uniform(0.95, 1.05, 3)
    shapes.append(
        _quad(
            pos,
            eu,
            ev,
            sz,
            sz,
            {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}},
            {"type": "area", "radiance": {"type": "rgb", "value": (warm * dist**2 * 1.2 / sz**2).tolist()}},
        )
    )
    focus_y = min(0.5 * top, 0.6)
    return {
        "shapes": shapes,
        "emitters": [{"type": "constant", "radiance": {"type": "rgb", "value": env}}],
        "camera": {
            "type": "orbit",
            "center": [0.0, focus_y, 0.0],
            "radius": float(rng.uniform(2.8, 3.6)),
            "elevation": [math.radians(18), math.radians(38)],
            "a0": rng.uniform(0, 2 * math.pi),
            "span": math.radians(rng.uniform(100, 180)),
        },
        "info": {"main": main},
    }


def _outdoor(rng: np.random.Generator) -> dict[str, Any]:
    shapes: list[dict] = []
    ex, ez = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    up = np.array([0.0, 1.0, 0.0])
    g = _mat_diffuse(tex_ground(rng, _pick(rng, ["grass", "gravel", "paving"])), rng.uniform(1.5, 3.0))
    shapes.append(_quad([0, 0, 0], ex, -ez, 150.0, 150.0, g.make(300.0, 300.0)))
    sw = rng.uniform(3.0, 4.5)  # street half width
    street = _tex(tex_street(rng), 1.0, 200.0 / rng.uniform(4.0, 8.0))
    shapes.append(
        _quad(
            [0, 0.004, 0],
            ex,
            -ez,
            sw,
            100.0,
            {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": street}},
        )
    )
    walk = rng.uniform(1.5, 3.0)  # sidewalk width
    pave = _mat_diffuse(tex_ground(rng, "paving"), rng.uniform(1.0, 2.0))
    for s in (-1, 1):
        shapes.append(
            _quad([s * (sw + walk / 2), 0.006, 0], ex, -ez, walk / 2, 100.0, pave.make(walk, 200.0))
        )
    # buildings in rows on both sides
    n_styles = int(rng.integers(3, 6))
    styles = [(tex_facade(rng), rng.uniform(1.6, 2.6), rng.uniform(2.8, 3.4)) for _ in range(n_styles)]
    roof = _mat_diffuse(tex_ground(rng, "gravel"), 2.0)
    for s in (-1, 1):
        z = -45.0 + rng.uniform(0, 5)
        while z < 45.0:
            width = rng.uniform(6.0, 14.0)
            depth = rng.uniform(6.0, 12.0)
            height = rng.uniform(5.0, 18.0)
            set_back = rng.uniform(0.3, 3.0)
            img, bay, storey = styles[int(rng.integers(n_styles))]
            face = _Material("diffuse", img)
            cx = s * (sw + walk + set_back + depth / 2)
            cz = z + width / 2
            c = np.array([cx, height / 2, cz])
            hx, hy, hz = depth / 2, height / 2, width / 2
            faces = [
                (c + ex * hx, -ez, up, hz, hy),
                (c - ex * hx, ez, up, hz, hy),
                (c + ez * hz, ex, up, hx, hy),
                (c - ez * hz, -ex, up, hx, hy),
            ]
            for p, u, v, a, b in faces:
                shapes.append(_quad(p, u, v, a, b, _diffuse(face.img, 2 * a / bay, 2 * b / storey)))
            shapes.append(_quad(c + up * hy, ex, -ez, hx, hz, roof.make(depth, width)))
            z += width + rng.uniform(0.0, 4.0)
    # trees and posts on the sidewalks, a few cylinders (tanks, columns) further away
    foliage = [_mat_diffuse(tex_foliage(rng), rng.uniform(0.5, 1.0)) for _ in range(2)]
    bark = _mat_diffuse(tex_bark(rng), 0.5)
    metal = _mat_metal(rng)
    for s in (-1, 1):
        z = -40.0 + rng.uniform(0, 6)
        while z < 40.0:
            x = s * (sw + walk * rng.uniform(0.4, 0.7))
            if rng.random() < 0.6:
                h = rng.uniform(1.8, 3.0)
                shapes += _cylinder([x, 0.0, z], rng.uniform(0.1, 0.18), h, bark)
                rc = rng.uniform(0.9, 1.6)
                shapes += _sphere([x, h + rc * 0.6, z], rc, foliage[int(rng.integers(2))])
            else:
                h = rng.uniform(3.5, 5.0)
                shapes += _cylinder([x, 0.0, z], 0.06, h, metal)
                shapes += _sphere(
                    [x, h + 0.12, z], 0.18, _mat_plastic(rng, tex_solid(rng, (0.9, 0.9, 0.8)), 1.0)
                )
            z += rng.uniform(6.0, 12.0)
    for _ in range(int(rng.integers(2, 5))):
        s = 1 if rng.random() < 0.5 else -1
        x = s * (sw + walk + rng.uniform(0.3, 1.2))
        z = rng.uniform(-20, 30)
        r = rng.uniform(0.3, 0.8)
        shapes += _cylinder([x, 0.0, z], r, rng.uniform(0.6, 1.6), _object_material(rng))
    el = math.radians(rng.uniform(25, 60))
    az = rng.uniform(0, 2 * math.pi)
    sun = np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])
    sky = sky_envmap(rng, sun)
    # the sun: a directional light giving 1.5-2.5x the sky's irradiance on the ground (a hazy
    # day: softer contrast than a clear one, so shadows are not lost in noise after exposure)
    e_sky = float(np.mean(sky[: sky.shape[0] // 2].mean(axis=(0, 1)))) * math.pi
    sun_rgb = np.array([1.0, 0.95, 0.85]) * rng.uniform(1.5, 2.5) * e_sky / math.sin(el)
    z0 = rng.uniform(-15, 0)
    return {
        "shapes": shapes,
        "emitters": [
            {"type": "envmap", "bitmap": sky},
            {
                "type": "directional",
                "direction": (-sun).tolist(),
                "irradiance": {"type": "rgb", "value": sun_rgb.tolist()},
            },
        ],
        "camera": {
            "type": "walk",
            "start": [rng.uniform(-0.5, 0.5) * sw, 0.0, z0],
            "length": float(rng.uniform(8.0, 14.0)),
            "height": [1.6, 2.2],
            "yaw": rng.uniform(-0.35, 0.35),
            "sway": rng.uniform(0.1, 0.3),
        },
        "info": {"street_half_width": sw, "sun_direction": sun.tolist()},
    }


def sky_envmap(rng: np.random.Generator, sun: np.ndarray, height: int = 64) -> np.ndarray:
    """A clear-sky lat-long map (linear RGB, Mitsuba ``envmap`` layout: row 0 = +y, column u at
    direction (sin 2pi u, ., -cos 2pi u)): blue zenith, pale horizon, a warm glow around ``sun``."""
    h, w = height, 2 * height
    v, u = np.mgrid[0:h, 0:w] + 0.5
    th, ph = v / h * np.pi, u / w * 2 * np.pi
    d = np.stack([np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)], -1)
    zen = _srgb_to_linear(_jitter(rng, (0.3, 0.5, 0.85), 0.08))
    hor = _srgb_to_linear(_jitter(rng, (0.8, 0.86, 0.92), 0.04))
    t = (1.0 - np.clip(d[..., 1], 0.0, 1.0)) ** rng.uniform(2.5, 4.0)
    sky = zen * (1 - t[..., None]) + hor * t[..., None]
    ang = np.arccos(np.clip(d @ sun, -1.0, 1.0))
    glow = rng.uniform(0.3, 0.8) * np.exp(-ang / 0.25) + 0.3 * np.exp(-ang / 1.0)
    sky = sky * (1.0 + glow[..., None] * np.array([1.0, 0.9, 0.7]))
    return sky.astype(np.float32)


_BUILDERS = {"room": _room, "object": _object, "outdoor": _outdoor}


def make_scene_spec(kind: str, seed: int) -> dict[str, Any]:
    """The scene ``kind`` of ``seed``: {"shapes", "emitters", "camera", "info"} (Mitsuba dicts with
    textures as numpy arrays and transforms as tuples; :func:`load_scene` builds it). Deterministic."""
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; expected one of {KINDS}")
    rng = np.random.default_rng([int(seed), KINDS.index(kind), 0x9A7B])
    spec = _BUILDERS[kind](rng)
    spec["kind"], spec["seed"] = kind, int(seed)
    return spec


# --------------------------------------------------------------------------------------------
# cameras
# --------------------------------------------------------------------------------------------
def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    """:func:`voxeltto.metrics.psnr` of two (H, W, 3) images."""
    def img(x):
        return torch.from_numpy(np.asarray(x, np.float64)).permute(2, 0, 1)[None]

    return float(psnr(img(a), img(b), clip=False)[0])


def look_at(eye, target, roll: float = 0.0) -> np.ndarray:
    """OpenCV w2c (4, 4) float64 of a camera at ``eye`` looking at ``target``, world up +y
    (:func:`voxeltto.core.look_at_w2c`)."""
    eye, target = torch.as_tensor(np.asarray(eye, float)), torch.as_tensor(np.asarray(target, float))
    return look_at_w2c(eye, target, roll=float(roll)).numpy()


def make_cameras(spec: dict[str, Any], n: int, res: int, seed: int | None = None):
    """``n`` OpenCV cameras (w2c (n, 4, 4), K (n, 3, 3), float64, already rounded to float32) on the
    scene's smooth path; fx = fy = FOCAL_FRACTION * res, principal point at the image centre."""
    cam = spec["camera"]
    rng = np.random.default_rng([int(spec["seed"] if seed is None else seed), 0xCA7])
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    ph = rng.uniform(0, 2 * math.pi, 6)
    wob = [np.sin(2 * math.pi * s * rng.uniform(0.4, 0.9) + ph[i]) for i in range(6)]
    roll = 0.03 * wob[5]
    if cam["type"] == "arc":
        a = cam["a0"] + cam["span"] * (s - 0.5)
        rx, rz = cam["radii"]
        h0, h1 = cam["height"]
        eye = np.stack([rx * np.cos(a), (h0 + h1) / 2 + (h1 - h0) / 2 * wob[0], rz * np.sin(a)], -1)
        t = np.asarray(cam["target"], float)
        tw = cam["target_wander"]
        target = t + np.stack([tw * wob[1], 0.15 * wob[2], tw * wob[3]], -1)
    elif cam["type"] == "orbit":
        a = cam["a0"] + cam["span"] * s
        e0, e1 = cam["elevation"]
        el = (e0 + e1) / 2 + (e1 - e0) / 2 * wob[0]
        r = cam["radius"] * (1.0 + 0.06 * wob[1])
        c = np.asarray(cam["center"], float)
        eye = c + np.stack([r * np.cos(el) * np.cos(a), r * np.sin(el), r * np.cos(el) * np.sin(a)], -1)
        target = c + np.stack([0.1 * wob[2], 0.05 * wob[3], 0.1 * wob[4]], -1)
    else:  # walk down the street (+z), looking ahead and a little to the side
        x0, _, z0 = cam["start"]
        h0, h1 = cam["height"]
        z = z0 + cam["length"] * s
        x = x0 + 0.6 * wob[0]
        y = (h0 + h1) / 2 + (h1 - h0) / 2 * wob[1]
        eye = np.stack([x, y, z], -1)
        yaw = cam["yaw"] + cam["sway"] * wob[2]
        look = np.stack([np.sin(yaw), 0.04 + 0.04 * wob[3], np.cos(yaw)], -1)
        target = eye + 10.0 * look
    w2c = np.stack([look_at(eye[i], target[i], float(roll[i])) for i in range(n)])
    f = FOCAL_FRACTION * res
    K = np.array([[f, 0.0, res / 2.0], [0.0, f, res / 2.0], [0.0, 0.0, 1.0]])
    K = np.repeat(K[None], n, 0)
    return w2c.astype(np.float32).astype(np.float64), K.astype(np.float32).astype(np.float64)


# --------------------------------------------------------------------------------------------
# Mitsuba: scene, sensors, rendering
# --------------------------------------------------------------------------------------------
def _to_mitsuba(mi, x):
    """Replace the spec's numpy textures and transform tuples by Mitsuba objects (recursively)."""
    if isinstance(x, dict):
        return {k: _to_mitsuba(mi, v) for k, v in x.items()}
    if isinstance(x, list):
        return [_to_mitsuba(mi, v) for v in x]
    if isinstance(x, np.ndarray):
        return mi.Bitmap(np.ascontiguousarray(x, dtype=np.float32))
    if isinstance(x, tuple) and len(x) == 2 and x[0] == "matrix":
        return mi.ScalarTransform4f(x[1])
    if isinstance(x, tuple) and len(x) == 2 and x[0] == "scale":
        return mi.ScalarTransform3f().scale(x[1])
    return x


def load_scene(mi, spec: dict[str, Any]):
    """A Mitsuba scene (path integrator, max depth MAX_DEPTH) of ``spec``'s shapes and emitters."""
    d: dict[str, Any] = {"type": "scene", "integrator": {"type": "path", "max_depth": MAX_DEPTH}}
    for i, s in enumerate(spec["shapes"]):
        d[f"shape_{i:04d}"] = _to_mitsuba(mi, s)
    for i, e in enumerate(spec.get("emitters", [])):
        d[f"emitter_{i}"] = _to_mitsuba(mi, e)
    return mi.load_dict(d)


def to_world_from_w2c(w2c: np.ndarray) -> np.ndarray:
    """Mitsuba sensor ``to_world`` (4, 4) of an OpenCV world-to-camera matrix.

    Mitsuba's camera looks along +z with +y up and +x to the image's left: OpenCV's axes turned
    180 degrees about z, hence the diag(-1, -1, 1, 1) on the right of camera-to-world."""
    return np.linalg.inv(np.asarray(w2c, np.float64)) @ np.diag([-1.0, -1.0, 1.0, 1.0])


def make_sensor(
    mi,
    w2c: np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    *,
    spp: int,
    sampler: str = "multijitter",
    centre: bool = False,
):
    """A Mitsuba ``perspective`` sensor for the OpenCV camera (w2c, K): box pixel filter; with
    ``centre`` one sample at each pixel centre (``stratified`` without jitter)."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if abs(fx - fy) > 1e-6 * fx or abs(float(K[0, 1])) > 0:
        raise ValueError(f"Mitsuba's perspective camera needs square pixels and no skew, got K={K.tolist()}")
    if centre:
        samp = {"type": "stratified", "sample_count": 1, "jitter": False}
    else:
        samp = {"type": sampler, "sample_count": int(spp)}
    return mi.load_dict(
        {
            "type": "perspective",
            "fov": math.degrees(2.0 * math.atan(width / (2.0 * fx))),
            "fov_axis": "x",
            "principal_point_offset_x": -(cx - width / 2.0) / width,
            "principal_point_offset_y": -(cy - height / 2.0) / height,
            "near_clip": NEAR_CLIP,
            "far_clip": FAR_CLIP,
            "to_world": mi.ScalarTransform4f(to_world_from_w2c(w2c).tolist()),
            "film": {
                "type": "hdrfilm",
                "width": int(width),
                "height": int(height),
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
            },
            "sampler": samp,
        }
    )


_HIDDEN = None


def _hide_emitters(mi):
    global _HIDDEN
    if _HIDDEN is None:
        _HIDDEN = mi.load_dict({"type": "path", "max_depth": MAX_DEPTH, "hide_emitters": True})
    return _HIDDEN


def render_linear(
    mi,
    scene,
    w2c,
    K,
    height: int,
    width: int,
    *,
    spp: int,
    seed: int = 0,
    sampler: str = "multijitter",
    hide_emitters: bool = False,
) -> np.ndarray:
    """Linear RGB (H, W, 3) float32 of the path-traced view (``hide_emitters``: without the
    directly visible emitters: light panels, sky)."""
    sensor = make_sensor(mi, w2c, K, height, width, spp=spp, sampler=sampler)
    integ = _hide_emitters(mi) if hide_emitters else None
    img = np.array(
        mi.render(scene, sensor=sensor, integrator=integ, seed=int(seed) & 0x7FFFFFFF, spp=int(spp))
    )
    return img[..., :3].astype(np.float32)


_AOV = None


def _aov(mi):
    global _AOV
    if _AOV is None:
        _AOV = mi.load_dict({"type": "aov", "aovs": "dd.y:depth"})
    return _AOV


def depth_from_ray_distance(t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera z of Mitsuba's depth AOV ``t`` (H, W): ray length from the near-clip point along the
    unit ray through each pixel centre; 0 (no hit) stays 0."""
    h, w = t.shape
    v, u = np.mgrid[0:h, 0:w] + 0.5
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    dz = 1.0 / np.sqrt(x * x + y * y + 1.0)  # z component of the unit ray
    return np.where(t > 0, t * dz + NEAR_CLIP, 0.0).astype(np.float32)


def render_depth(mi, scene, w2c, K, height: int, width: int) -> np.ndarray:
    """Camera z (H, W) float32 at each pixel centre (one ray per pixel), 0 where nothing is hit."""
    sensor = make_sensor(mi, w2c, K, height, width, spp=1, centre=True)
    t = np.array(mi.render(scene, sensor=sensor, integrator=_aov(mi), spp=1))[..., -1]
    return depth_from_ray_distance(t.astype(np.float64), np.asarray(K, np.float64))


def choose_exposure(
    linear: np.ndarray, target: float = TARGET_MEAN, max_clipped: float = 0.03, lit: np.ndarray | None = None
) -> float:
    """The scale s with mean(linear_to_srgb(s * linear)) == target (bisection in log s), lowered
    where needed so that at most ``max_clipped`` of the pixels of ``lit`` (the same views without
    directly visible emitters; default ``linear``) saturate (a channel above 1)."""
    if float(np.max(linear)) <= 0:
        return 1.0
    lo, hi = -12.0, 12.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if float(linear_to_srgb(np.exp(mid) * linear).mean()) < target:
            lo = mid
        else:
            hi = mid
    s = float(np.exp(0.5 * (lo + hi)))
    peak = float(np.quantile(np.asarray(linear if lit is None else lit).max(axis=-1), 1.0 - max_clipped))
    return min(s, 1.0 / peak) if peak > 0 else s


def _view_seed(seed: int, view: int, repeat: int = 0) -> int:
    return (int(seed) * 7919 + 1009 * int(view) + 104_729 * int(repeat)) & 0x7FFFFFFF


# --------------------------------------------------------------------------------------------
# one scene
# --------------------------------------------------------------------------------------------
def render_scene(
    kind: str,
    seed: int,
    out_dir: str | Path,
    *,
    res: int = 224,
    n_views: int = 16,
    spp: int = 128,
    noise_view: int | None = 1,
    preview_res: int = 56,
    preview_spp: int = 16,
    threads: int = 1,
    log=print,
) -> dict[str, Any]:
    """Render scene (kind, seed) into ``out_dir``; returns its meta. Written last (atomically):
    ``views.safetensors``, so a folder with one is complete."""
    import torch

    from voxeltto.core import Cameras
    from voxeltto.data.views import Views
    from voxeltto.io.cameras_json import write_cameras_json
    from voxeltto.io.images import save_image

    mi = setup_mitsuba(threads)
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    spec = make_scene_spec(kind, seed)
    scene = load_scene(mi, spec)
    w2c, K = make_cameras(spec, n_views, res)
    # exposure from a small preview of a few views (scales every emitter alike)
    pv = sorted({0, n_views // 3, (2 * n_views) // 3, n_views - 1})
    Kp = K[0].copy()
    Kp[:2] *= preview_res / res
    prev = [
        render_linear(
            mi, scene, w2c[i], Kp, preview_res, preview_res, spp=preview_spp, seed=_view_seed(seed, i, 7)
        )
        for i in pv
    ]
    lit = [
        render_linear(
            mi,
            scene,
            w2c[i],
            Kp,
            preview_res,
            preview_res,
            spp=preview_spp,
            seed=_view_seed(seed, i, 7),
            hide_emitters=True,
        )
        for i in pv
    ]
    exposure = choose_exposure(np.stack(prev), lit=np.stack(lit))
    images, depths, secs = [], [], []
    noise_db = None
    for i in range(n_views):
        t0 = time.perf_counter()
        lin = render_linear(mi, scene, w2c[i], K[i], res, res, spp=spp, seed=_view_seed(seed, i))
        if not np.isfinite(lin).all():
            raise RuntimeError(f"{kind} seed {seed} view {i}: non-finite pixels")
        rgb = linear_to_srgb(exposure * lin).astype(np.float32)
        dep = render_depth(mi, scene, w2c[i], K[i], res, res)
        secs.append(time.perf_counter() - t0)
        images.append(rgb)
        depths.append(dep)
        msg = ""
        if noise_view is not None and i == noise_view:
            t1 = time.perf_counter()
            lin2 = render_linear(mi, scene, w2c[i], K[i], res, res, spp=spp, seed=_view_seed(seed, i, 1))
            noise_db = _psnr(rgb, linear_to_srgb(exposure * lin2))
            msg = f"  noise floor {noise_db:.2f} dB ({time.perf_counter() - t1:.1f} s)"
        log(
            f"[{kind} {seed}] view {i + 1}/{n_views}: {secs[-1]:.1f} s, mean {rgb.mean():.3f}, "
            f"depth valid {float((dep > 0).mean()):.0%}{msg}"
        )
    inputs, tests = list(range(0, n_views, 2)), list(range(1, n_views, 2))
    names = [f"frame_{i:05d}" for i in range(n_views)]
    imgs = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()
    cams = Cameras(torch.from_numpy(w2c).float(), torch.from_numpy(K).float(), res, res)
    total = time.perf_counter() - t_start
    import mitsuba

    meta = {
        "dataset": "pathtraced",
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "kind": kind,
        "seed": int(seed),
        "spp": int(spp),
        "noise_floor_db": noise_db,
        "noise_view": noise_view,
        "input_views": inputs,
        "test_views": tests,
        "exposure": exposure,
        "focal_fraction": FOCAL_FRACTION,
        "max_depth": MAX_DEPTH,
        "renderer": f"mitsuba {mitsuba.__version__} {VARIANT} path",
        "sampler": "multijitter",
        "pixel_filter": "box",
        "color": "sRGB of clip(exposure * linear radiance, 0, 1)",
        "depth": "camera z in metres at pixel centres, 0 = no surface (sky)",
        "render_seconds": total,
        "seconds_per_view": float(np.mean(secs)),
        "threads": int(threads),
        "scene": spec["info"],
        "depth_scale": 1.0,
        "image_mean": float(np.mean(images)),
        "depth_valid_fraction": float(np.mean(np.stack(depths) > 0)),
    }
    views = Views(imgs, cams, torch.from_numpy(np.stack(depths)), names, meta)
    for i in inputs:
        save_image(out_dir / "images" / f"{names[i]}.png", imgs[i])
    write_cameras_json(
        out_dir / "cameras.json",
        cams[inputs],
        [f"images/{names[i]}.png" for i in inputs],
        extra={
            "generator": GENERATOR,
            "generator_version": GENERATOR_VERSION,
            "kind": kind,
            "seed": int(seed),
            "split": "input views (even indices) of views.safetensors",
        },
    )
    views.save(out_dir / "views.safetensors")
    log(f"[{kind} {seed}] done in {total:.0f} s -> {out_dir}")
    return meta


def _complete(folder: Path, seed: int, spp: int, res: int, n_views: int) -> bool:
    if not (folder / "views.safetensors").is_file():
        return False
    try:
        from voxeltto.data.views import Views

        v = Views.load(folder / "views.safetensors")
    except Exception:
        return False
    m = v.meta
    return (
        m.get("seed") == seed
        and m.get("spp") == spp
        and v.height == res
        and len(v) == n_views
        and m.get("generator_version") == GENERATOR_VERSION
    )


# --------------------------------------------------------------------------------------------
# a numerical check of the camera conventions (the tests do the same at tiny sizes)
# --------------------------------------------------------------------------------------------
def emissive_ball_scene(mi, center: np.ndarray, radius: float):
    """A scene of one emissive sphere (radiance 1) and nothing else: the camera-convention probe."""
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 1},
            "ball": {
                "type": "sphere",
                "center": np.asarray(center, dtype=float).tolist(),
                "radius": float(radius),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
        }
    )


def self_check(threads: int = 1, height: int = 48, width: int = 64) -> dict[str, float]:
    """An emissive sphere at a known point and a tilted plane: the sphere's pixel centroid against
    the OpenCV projection, the depth at it against camera z, the plane's depth against analytic z."""
    mi = setup_mitsuba(threads)
    w2c = look_at([1.0, 1.5, -3.0], [0.2, 0.6, 0.5], roll=0.1)
    f = 0.9 * width
    K = np.array([[f, 0, width / 2 + 4.0], [0, f, height / 2 - 3.0], [0, 0, 1.0]])
    X = np.array([0.45, 0.85, 0.4])
    Xc = w2c[:3, :3] @ X + w2c[:3, 3]
    uv = (K @ Xc)[:2] / Xc[2]
    r = 0.05
    scene = emissive_ball_scene(mi, X, r)
    img = render_linear(mi, scene, w2c, K, height, width, spp=256)[..., 0]
    v, u = np.mgrid[0:height, 0:width] + 0.5
    cen = np.array([(img * u).sum(), (img * v).sum()]) / img.sum()
    dep = render_depth(mi, scene, w2c, K, height, width)
    j, i = int(cen[1]), int(cen[0])
    # analytic camera z of the sphere surface along the ray through pixel centre (i, j)
    d = np.linalg.inv(K) @ np.array([i + 0.5, j + 0.5, 1.0])
    dn = d / np.linalg.norm(d)
    b = dn @ Xc
    t = b - math.sqrt(b * b - (Xc @ Xc - r * r))
    z_hit = t * dn[2]
    # a tilted plane: n . X_cam = h in camera coordinates -> z = h / (n . K^-1 p)
    n = np.array([0.3, -0.4, -1.0])
    n /= np.linalg.norm(n)
    R_c2w = w2c[:3, :3].T
    n_w = R_c2w @ n
    p0_w = R_c2w @ (np.array([0.0, 0.0, 4.0]) - w2c[:3, 3])  # the camera-space point (0, 0, 4)
    h = float(n @ np.array([0.0, 0.0, 4.0]))
    eu = np.cross(n_w, [0.0, 1.0, 0.0])
    eu /= np.linalg.norm(eu)
    ev = np.cross(n_w, eu)
    plane = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 1},
            "p": _to_mitsuba(mi, _quad(p0_w, eu, ev, 50.0, 50.0, {"type": "diffuse"})),
        }
    )
    zp = render_depth(mi, plane, w2c, K, height, width)
    pix = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    z_true = h / (pix @ n)
    return {
        "centroid_error_px": float(np.linalg.norm(cen - uv)),
        "depth_rel_error_at_centroid": float(abs(dep[j, i] - z_hit) / z_hit),
        "depth_vs_centre_z": float(abs(dep[j, i] - Xc[2]) / Xc[2]),
        "plane_depth_max_rel_error": float(np.max(np.abs(zp - z_true) / z_true)),
    }


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def parse_spp(text: str, kinds=KINDS) -> dict[str, int]:
    """``--spp``: one number for every kind ("64") or per kind ("room=49,object=36,outdoor=64";
    kinds not named keep :data:`DEFAULT_SPP`)."""
    text = str(text).strip()
    if "=" not in text:
        return {k: int(text) for k in kinds}
    out = dict(DEFAULT_SPP)
    for part in text.split(","):
        k, _, v = part.partition("=")
        if k.strip() not in KINDS:
            raise ValueError(f"--spp: unknown kind {k.strip()!r}")
        out[k.strip()] = int(v)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", default="data/pathtraced", help="output folder (one sub-folder per scene)")
    p.add_argument("--kinds", default=",".join(KINDS), help="comma-separated scene kinds")
    p.add_argument("--per-kind", type=int, default=3, help="scenes per kind")
    p.add_argument(
        "--seed-base",
        type=int,
        default=DEFAULT_SEED_BASE,
        help="scene k of kind index j gets seed base + 1000 j + k",
    )
    p.add_argument(
        "--spp",
        default=",".join(f"{k}={v}" for k, v in DEFAULT_SPP.items()),
        help="RGB samples per pixel: one number, or per kind as room=49,object=36,outdoor=64",
    )
    p.add_argument("--res", type=int, default=224, help="square image size in pixels")
    p.add_argument("--views", type=int, default=16, help="views per scene (even: input, odd: test)")
    p.add_argument("--threads", type=int, default=1, help="Mitsuba render threads")
    p.add_argument("--overwrite", action="store_true", help="re-render scenes that are already complete")
    p.add_argument("--check", action="store_true", help="run the camera-convention self check and exit")
    a = p.parse_args(argv)
    if a.check:
        print(json.dumps(self_check(a.threads), indent=1))
        return 0
    kinds = [k.strip() for k in a.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        p.error(f"unknown kinds {bad}; expected some of {KINDS}")
    try:
        spp = parse_spp(a.spp)
    except ValueError as e:
        p.error(str(e))
    if a.views < 2 or a.res < 8 or min(spp.values()) < 1 or a.per_kind < 1:
        p.error("need --views >= 2, --res >= 8, --spp >= 1, --per-kind >= 1")
    out = Path(a.out)
    t0 = time.perf_counter()
    from voxeltto.io.atomic import atomic_write_text

    index_path = out / "index.json"
    index = json.loads(index_path.read_text()) if index_path.is_file() else {}
    index.setdefault("scenes", {})
    for kind in kinds:
        for k in range(a.per_kind):
            seed = scene_seed(kind, k, a.seed_base)
            folder = out / f"{kind}_{k}"
            if not a.overwrite and _complete(folder, seed, spp[kind], a.res, a.views):
                print(f"[{kind} {seed}] complete in {folder}, skipped (--overwrite to redo)")
                continue
            meta = render_scene(
                kind, seed, folder, res=a.res, n_views=a.views, spp=spp[kind], threads=a.threads
            )
            index["scenes"][folder.name] = {
                key: meta[key]
                for key in (
                    "kind",
                    "seed",
                    "spp",
                    "noise_floor_db",
                    "exposure",
                    "image_mean",
                    "depth_valid_fraction",
                    "render_seconds",
                    "seconds_per_view",
                )
            }
            index.update(generator=GENERATOR, generator_version=GENERATOR_VERSION, res=a.res, views=a.views)
            atomic_write_text(index_path, json.dumps(index, indent=1) + "\n")
    for name, m in sorted(index["scenes"].items()):
        db = m["noise_floor_db"]
        print(
            f"{name}: spp {m['spp']}, {m['render_seconds']:.0f} s ({m['seconds_per_view']:.1f} s/view), "
            f"mean {m['image_mean']:.3f}, depth valid {m['depth_valid_fraction']:.0%}"
            + (f", noise floor {db:.2f} dB" if db is not None else "")
        )
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
