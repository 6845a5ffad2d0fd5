"""Materials and shapes as Mitsuba dicts (numpy arrays for the textures; :func:`~.mitsuba.load_scene`
converts them)."""

from __future__ import annotations

import math

import numpy as np

from .textures import _pick, tex_fabric, tex_marble, tex_solid, tex_tiles, tex_wood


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
