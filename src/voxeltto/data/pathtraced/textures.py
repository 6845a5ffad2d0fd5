"""Procedural textures: numpy, tileable, built in sRGB and returned as linear RGB float32 (n, n, 3)."""

from __future__ import annotations

import numpy as np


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
