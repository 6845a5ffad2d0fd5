"""The Mitsuba glue: the variant set-up, the scene and sensors from a spec, the RGB and depth
renders, the sRGB encoding and the exposure."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .settings import DEFAULT_SEED_BASE, FAR_CLIP, KINDS, MAX_DEPTH, NEAR_CLIP, TARGET_MEAN, VARIANT
from .textures import linear_to_srgb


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
