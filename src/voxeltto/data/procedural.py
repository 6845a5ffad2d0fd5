"""Procedural scenes: analytic primitives, procedural textures, Lambertian shading, a ray caster.

The embedded default data for tests, the demo and small training runs. Everything is
deterministic by seed and vectorised in torch (one ray per pixel centre, all primitives tested
against all rays), so clips can be generated on the fly.

World frame: metres, +y up, ground/floor at y = 0. Cameras are OpenCV world-to-camera as
everywhere else. Depth is exact camera z of the first hit; sky pixels get depth 0 (invalid).
Shading (``style``): ``"flat"`` (default) is Lambertian (directional lights + one point light +
ambient, no shadows and no specular), so a surface point has the same colour in every view;
``"shaded"`` adds cast shadows (a shadow ray per light; rooms' walls do not block their
directional lights, which stand for light through windows), Blinn-Phong highlights of a
per-primitive strength and sharpness (view-dependent colour) and a per-view exposure gain in
[0.8, 1.25] (auto-exposure), the departures from constant brightness that photographs have.

    views = procedural_views(seed=0, n_views=8, height=224, width=448, kind="room")
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from voxeltto.core import Cameras, intrinsics_matrix, look_at_w2c
from voxeltto.core.errors import InputError

from .textures import eval_texture, random_texture
from .views import Views

__all__ = [
    "Primitive",
    "Scene",
    "SCENE_KINDS",
    "TRAJECTORY_KINDS",
    "make_scene",
    "make_trajectory",
    "render_views",
    "procedural_views",
]

SCENE_KINDS = ("room", "object", "outdoor")
TRAJECTORY_KINDS = ("orbit", "walk", "video")
STYLES = ("flat", "shaded")
PRIMITIVE_KINDS = ("box", "sphere", "cylinder", "plane", "room")
GENERATOR_VERSION = 1  # bump when scenes or rendering change (invalidates disk caches)
_EPS = 1e-4


@dataclass
class Primitive:
    """One analytic surface in world space.

    kind: box (half extents ``size``), sphere (radius size[0]), cylinder (local +y axis, radius
    size[0], half height size[1]), plane (finite two-sided quad in local xz, half extents
    size[0], size[2]) or room (a box seen from inside, normals inward).
    center: (3,); rot: (3, 3) local-to-world rotation; texture: spec from :func:`random_texture`.
    """

    kind: str
    center: list[float]
    rot: list[list[float]]
    size: list[float]
    texture: dict[str, Any]

    def __post_init__(self) -> None:
        if self.kind not in PRIMITIVE_KINDS:
            raise ValueError(f"unknown primitive kind {self.kind!r}; expected one of {PRIMITIVE_KINDS}")


@dataclass
class Scene:
    """A procedural scene plus where cameras may safely go.

    lights: directional lights as (direction towards the light (3,), rgb (3,)); point_light:
    (position, rgb, falloff radius) or None; ambient: rgb; sky: (zenith rgb, horizon rgb) or None
    when every ray hits something; cam_center / cam_extent: an axis-aligned box free of
    geometry where camera centres go; focus: the point orbits look at; orbit_radius: (min, max).
    """

    kind: str
    seed: int
    primitives: list[Primitive]
    lights: list[tuple[list[float], list[float]]]
    ambient: list[float]
    point_light: tuple[list[float], list[float], float] | None
    sky: tuple[list[float], list[float]] | None
    cam_center: list[float]
    cam_extent: list[float]
    focus: list[float]
    orbit_radius: tuple[float, float]
    meta: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# scene generation
# --------------------------------------------------------------------------------------------
def _yaw(a: float) -> list[list[float]]:
    c, s = math.cos(a), math.sin(a)
    return [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]


def _random_rot(rng: np.random.Generator) -> list[list[float]]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return R.tolist()


def _random_object(
    rng: np.random.Generator, pos_xz: tuple[float, float], size: float, tex_scale: float, tilt: bool = False
) -> tuple[Primitive, float]:
    """A primitive standing on y = 0 at ``pos_xz``; returns it and its xz bounding radius."""
    kind = str(rng.choice(["box", "box", "sphere", "cylinder"]))
    x, z = pos_xz
    tex = random_texture(rng, scale=tex_scale)
    if kind == "box":
        half = (rng.uniform(0.4, 1.0, size=3) * size).tolist()
        rot = _yaw(rng.uniform(0, 2 * math.pi))
        prim = Primitive("box", [x, half[1], z], rot, half, tex)
        return prim, float(math.hypot(half[0], half[2]))
    if kind == "sphere":
        r = float(rng.uniform(0.4, 0.9) * size)
        rot = _random_rot(rng)  # spheres look the same; the texture turns
        lift = float(rng.uniform(0.0, 0.5) * r)
        return Primitive("sphere", [x, r + lift, z], rot, [r, r, r], tex), r
    r = float(rng.uniform(0.25, 0.6) * size)
    hh = float(rng.uniform(0.5, 1.5) * size)
    rot = _yaw(rng.uniform(0, 2 * math.pi))
    return Primitive("cylinder", [x, hh, z], rot, [r, hh, r], tex), r


def _lights(rng: np.random.Generator, n_dir: int) -> tuple[list, list[float]]:
    lights = []
    for _ in range(n_dir):
        d = rng.normal(size=3)
        d[1] = abs(d[1]) + 0.5  # mostly from above
        d /= np.linalg.norm(d)
        tint = rng.uniform(0.75, 1.0, size=3)
        lights.append((d.tolist(), (tint * rng.uniform(0.4, 0.8)).tolist()))
    ambient = (rng.uniform(0.2, 0.35) * rng.uniform(0.85, 1.0, size=3)).tolist()
    return lights, ambient


def _free(
    xz: tuple[float, float],
    r: float,
    placed: list[tuple[float, float, float]],
    keep_out: tuple[float, float, float, float],
) -> bool:
    """xz disc of radius r clear of placed discs and of the keep-out rectangle (cx, cz, hx, hz)."""
    x, z = xz
    cx, cz, hx, hz = keep_out
    dx = max(abs(x - cx) - hx, 0.0)
    dz = max(abs(z - cz) - hz, 0.0)
    if math.hypot(dx, dz) < r + 0.25:
        return False
    return all(math.hypot(x - px, z - pz) > r + pr + 0.05 for px, pz, pr in placed)


def make_scene(seed: int, kind: str = "room") -> Scene:
    """A random scene of ``kind`` ("room", "object" or "outdoor"), deterministic in (seed, kind)."""
    if kind not in SCENE_KINDS:
        raise InputError(f"unknown scene kind {kind!r}; expected one of {SCENE_KINDS}")
    rng = np.random.default_rng([int(seed), SCENE_KINDS.index(kind), 7919])
    prims: list[Primitive] = []
    placed: list[tuple[float, float, float]] = []
    if kind == "room":
        W, D, H = rng.uniform(4.5, 8.0), rng.uniform(4.5, 8.0), rng.uniform(2.6, 3.4)
        # walls, floor, ceiling: one inside-out box with a texture per face family
        room = Primitive(
            "room", [0.0, H / 2, 0.0], _yaw(0.0), [W / 2, H / 2, D / 2], random_texture(rng, scale=0.8)
        )
        room.texture["floor"] = random_texture(rng, scale=0.5)
        room.texture["ceiling"] = random_texture(rng, kind="noise", scale=1.0)
        prims.append(room)
        cam_c, cam_e = [0.0, 1.5, 0.0], [W / 4 - 0.2, 0.25, D / 4 - 0.2]
        keep = (0.0, 0.0, W / 4 + 0.1, D / 4 + 0.1)
        for _ in range(int(rng.integers(4, 9))):
            for _try in range(30):
                size = float(rng.uniform(0.3, 0.7))
                xz = (
                    float(rng.uniform(-W / 2 + 0.3, W / 2 - 0.3)),
                    float(rng.uniform(-D / 2 + 0.3, D / 2 - 0.3)),
                )
                prim, r = _random_object(rng, xz, size, tex_scale=0.25)
                inside = (
                    abs(xz[0]) + r < W / 2
                    and abs(xz[1]) + r < D / 2
                    and prim.center[1] + prim.size[1] < H - 0.1
                )
                if inside and _free(xz, r, placed, keep):
                    prims.append(prim)
                    placed.append((xz[0], xz[1], r))
                    break
        # paintings: thin quads on walls (image-patch textures)
        for _ in range(int(rng.integers(1, 4))):
            wall = int(rng.integers(0, 4))
            hw, hh = float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.25, 0.6))
            y = float(rng.uniform(1.0, H - 0.8))
            along = float(rng.uniform(-1.0, 1.0))
            tex = random_texture(rng, kind="patch", scale=0.4)
            off = 0.01
            if wall < 2:  # walls at z = -+D/2, quad normal along z
                sgn = -1.0 if wall == 0 else 1.0
                c = [along * (W / 2 - hw - 0.1), y, sgn * (D / 2 - off)]
                rot = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]  # local y -> world -z
            else:
                sgn = -1.0 if wall == 2 else 1.0
                c = [sgn * (W / 2 - off), y, along * (D / 2 - hw - 0.1)]
                rot = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # local y -> world x
            prims.append(Primitive("plane", c, rot, [hw, 0.0, hh], tex))
        lights, ambient = _lights(rng, int(rng.integers(1, 3)))
        ambient = [a * 1.6 for a in ambient]  # indoor: walls bounce light, keep rooms readable
        point = (
            [float(rng.uniform(-W / 4, W / 4)), H - 0.3, float(rng.uniform(-D / 4, D / 4))],
            (rng.uniform(0.5, 1.0, size=3) * 0.6).tolist(),
            float(max(W, D) * 0.6),
        )
        return Scene(
            kind,
            int(seed),
            prims,
            lights,
            ambient,
            point,
            None,
            cam_c,
            cam_e,
            [0.0, 1.2, 0.0],
            (min(W, D) / 4 - 0.3, min(W, D) / 4 - 0.1),
            {"room_size": [W, H, D]},
        )
    if kind == "object":
        ground = Primitive(
            "plane", [0.0, 0.0, 0.0], _yaw(0.0), [6.0, 0.0, 6.0], random_texture(rng, scale=0.6)
        )
        prims.append(ground)
        n = int(rng.integers(2, 6))
        for i in range(n):
            for _try in range(30):
                rad = 0.0 if i == 0 else float(rng.uniform(0.4, 1.1))
                ang = float(rng.uniform(0, 2 * math.pi))
                xz = (rad * math.cos(ang), rad * math.sin(ang))
                prim, r = _random_object(rng, xz, float(rng.uniform(0.3, 0.55)), tex_scale=0.15)
                if _free(xz, r, placed, (0.0, 0.0, -1.0, -1.0)) and math.hypot(*xz) + r < 1.6:
                    prims.append(prim)
                    placed.append((xz[0], xz[1], r))
                    break
        lights, ambient = _lights(rng, int(rng.integers(1, 4)))
        sky = (_sky_color(rng, zenith=True), _sky_color(rng, zenith=False))
        return Scene(
            kind,
            int(seed),
            prims,
            lights,
            ambient,
            None,
            sky,
            [0.0, 1.0, 0.0],
            [3.2, 0.6, 3.2],
            [0.0, 0.4, 0.0],
            (2.6, 3.6),
            {},
        )
    # outdoor: ground, sky, buildings/trees/rocks beside a clear corridor along z
    prims.append(
        Primitive(
            "plane",
            [0.0, 0.0, 0.0],
            _yaw(0.0),
            [80.0, 0.0, 80.0],
            random_texture(rng, kind=str(rng.choice(["noise", "patch", "checker"])), scale=1.5),
        )
    )
    corridor = (0.0, 0.0, 2.0, 14.0)
    for _ in range(int(rng.integers(12, 24))):
        for _try in range(30):
            xz = (float(rng.uniform(-18, 18)), float(rng.uniform(-22, 22)))
            typ = rng.uniform()
            if typ < 0.4:  # building
                half = [
                    float(rng.uniform(1.0, 3.0)),
                    float(rng.uniform(1.5, 5.0)),
                    float(rng.uniform(1.0, 3.0)),
                ]
                prim = Primitive(
                    "box",
                    [xz[0], half[1], xz[1]],
                    _yaw(rng.uniform(0, 2 * math.pi)),
                    half,
                    random_texture(rng, kind=str(rng.choice(["stripes", "checker", "patch"])), scale=0.8),
                )
                r = math.hypot(half[0], half[2])
                extra = []
            elif typ < 0.75:  # tree: trunk + crown
                hh = float(rng.uniform(0.8, 1.8))
                rt = float(rng.uniform(0.12, 0.3))
                prim = Primitive(
                    "cylinder",
                    [xz[0], hh, xz[1]],
                    _yaw(0.0),
                    [rt, hh, rt],
                    random_texture(rng, kind="stripes", scale=0.2),
                )
                rc = float(rng.uniform(0.7, 1.4))
                extra = [
                    Primitive(
                        "sphere",
                        [xz[0], 2 * hh + rc * 0.7, xz[1]],
                        _random_rot(rng),
                        [rc] * 3,
                        random_texture(rng, kind="noise", scale=0.4),
                    )
                ]
                r = rc
            else:
                prim, r = _random_object(rng, xz, float(rng.uniform(0.4, 1.0)), tex_scale=0.4)
                extra = []
            if _free(xz, r, placed, corridor):
                prims.append(prim)
                prims.extend(extra)
                placed.append((xz[0], xz[1], r))
                break
    lights, ambient = _lights(rng, 1)
    sky = (_sky_color(rng, zenith=True), _sky_color(rng, zenith=False))
    return Scene(
        kind,
        int(seed),
        prims,
        lights,
        ambient,
        None,
        sky,
        [0.0, 1.6, 0.0],
        [1.2, 0.2, 10.0],
        [0.0, 1.5, 12.0],
        (0.5, 1.0),
        {},
    )


def _sky_color(rng: np.random.Generator, zenith: bool) -> list[float]:
    if zenith:
        return (
            (np.array([0.25, 0.45, 0.85]) * rng.uniform(0.8, 1.1) + rng.uniform(-0.05, 0.05, 3))
            .clip(0, 1)
            .tolist()
        )
    return (
        (np.array([0.8, 0.85, 0.9]) * rng.uniform(0.85, 1.05) + rng.uniform(-0.05, 0.05, 3))
        .clip(0, 1)
        .tolist()
    )


# --------------------------------------------------------------------------------------------
# trajectories
# --------------------------------------------------------------------------------------------
def make_trajectory(
    scene: Scene,
    n: int,
    kind: str = "video",
    height: int = 224,
    width: int = 448,
    seed: int = 0,
    *,
    hfov_deg: tuple[float, float] = (55.0, 75.0),
) -> Cameras:
    """``n`` sequential cameras (float32) moving smoothly through ``scene``'s free region.

    orbit: a circular arc around ``scene.focus``; walk: a straight forward walk with a gentle
    yaw sway; video: a smooth random path (sums of sinusoids) with a wandering look-at target and
    a little roll. One shared pinhole intrinsics per trajectory (random horizontal FoV in
    ``hfov_deg``, principal point jittered by up to 2 % of the image).
    """
    if kind not in TRAJECTORY_KINDS:
        raise InputError(f"unknown trajectory kind {kind!r}; expected one of {TRAJECTORY_KINDS}")
    if n < 1:
        raise InputError(f"need at least one camera, got n={n}")
    if height <= 0 or width <= 0:
        raise InputError(f"image size must be positive, got {height}x{width}")
    rng = np.random.default_rng([int(seed), int(scene.seed), TRAJECTORY_KINDS.index(kind), 104729])
    c0 = np.array(scene.cam_center)
    ext = np.array(scene.cam_extent)
    focus = np.array(scene.focus)
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    roll = np.zeros(n)
    if kind == "orbit":
        r = rng.uniform(*scene.orbit_radius)
        a0 = rng.uniform(0, 2 * math.pi)
        span = rng.uniform(0.5, 1.0) * 2 * math.pi * (n / max(n, 2))
        a = a0 + span * s
        y = c0[1] + ext[1] * 0.8 * np.sin(2 * math.pi * s + rng.uniform(0, 2 * math.pi))
        eye = np.stack([focus[0] + r * np.cos(a), y, focus[2] + r * np.sin(a)], -1)
        if scene.kind == "room":  # inside a room the orbit looks outwards, at the walls
            target = eye + np.stack([np.cos(a), -0.15 * np.ones(n), np.sin(a)], -1)
        else:
            target = np.repeat(focus[None], n, 0)
    elif kind == "walk":
        if scene.kind == "outdoor":
            head = np.array([0.0, 0.0, 1.0])
        else:
            ang = rng.uniform(0, 2 * math.pi)
            head = np.array([math.cos(ang), 0.0, math.sin(ang)])
        side = np.array([-head[2], 0.0, head[0]])
        reach = ext[[0, 2]].min() if scene.kind != "outdoor" else ext[2]
        off = rng.uniform(-0.5, 0.5) * (ext[0] if scene.kind == "outdoor" else reach) * side
        t = (s - 0.5) * 2.0 * reach * 0.9
        eye = (
            c0 + off + t[:, None] * head[None] + np.array([0.0, 1.0, 0.0]) * 0.03 * np.sin(s * 12.0)[:, None]
        )
        yaw = 0.25 * np.sin(2 * math.pi * s * rng.uniform(0.5, 1.5) + rng.uniform(0, 2 * math.pi))
        look = np.cos(yaw)[:, None] * head + np.sin(yaw)[:, None] * side
        if scene.kind == "object":  # walk past the object, looking at it
            eye = (
                focus
                + np.array([0.0, c0[1] - focus[1], 0.0])
                + scene.orbit_radius[1] * side * -1
                + t[:, None] * head
            )
            target = np.repeat(focus[None], n, 0)
        else:
            target = eye + look + np.array([0.0, -0.1, 0.0])
    else:  # video
        eye = np.repeat(c0[None], n, 0).astype(np.float64)
        for k in range(3):
            for _ in range(2):
                f = rng.uniform(0.2, 1.0)
                eye[:, k] += ext[k] * 0.5 * np.sin(2 * math.pi * f * s + rng.uniform(0, 2 * math.pi))
        if scene.kind == "object":
            rad = np.linalg.norm((eye - focus)[:, [0, 2]], axis=1)
            rmin = scene.orbit_radius[0]
            scale = np.maximum(1.0, rmin / np.maximum(rad, 1e-6))  # stay outside the objects
            eye[:, 0] = focus[0] + (eye[:, 0] - focus[0]) * scale
            eye[:, 2] = focus[2] + (eye[:, 2] - focus[2]) * scale
            target = focus + 0.3 * np.stack([np.sin(2 * math.pi * s + k) for k in range(3)], -1)
        else:
            ang = rng.uniform(0, 2 * math.pi) + rng.uniform(0.3, 1.2) * np.sin(2 * math.pi * s * 0.5)
            if scene.kind == "outdoor":
                ang = math.pi / 2 + 0.4 * np.sin(2 * math.pi * s * 0.5 + rng.uniform(0, 6))
            look = np.stack([np.cos(ang), -0.1 + 0.1 * np.sin(2 * math.pi * s), np.sin(ang)], -1)
            target = eye + look
        roll = 0.05 * np.sin(2 * math.pi * s * rng.uniform(0.5, 1.5) + rng.uniform(0, 6))
    w2c = look_at_w2c(torch.from_numpy(eye), torch.from_numpy(target), roll=torch.from_numpy(roll))
    hfov = math.radians(rng.uniform(*hfov_deg))
    fx = (width / 2.0) / math.tan(hfov / 2.0)
    cx = width / 2.0 + rng.uniform(-0.02, 0.02) * width
    cy = height / 2.0 + rng.uniform(-0.02, 0.02) * height
    K = intrinsics_matrix(
        torch.full((n,), fx), torch.full((n,), fx), torch.full((n,), cx), torch.full((n,), cy)
    ).to(torch.float64)
    return Cameras(w2c.float(), K.float(), height, width)


# --------------------------------------------------------------------------------------------
# ray casting
# --------------------------------------------------------------------------------------------
def _intersect(kind: str, size: Tensor, o: Tensor, d: Tensor) -> Tensor:
    """Distances (M,) along unit rays (local frame) to the primitive; inf where missed."""
    inf = torch.full_like(d[:, 0], math.inf)
    if kind in ("box", "room"):
        dd = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
        t1, t2 = (-size - o) / dd, (size - o) / dd
        tn = torch.minimum(t1, t2).amax(dim=1)
        tf = torch.maximum(t1, t2).amin(dim=1)
        if kind == "box":
            return torch.where((tf >= tn) & (tn > _EPS), tn, inf)
        return torch.where((tf >= tn) & (tf > _EPS) & (tn <= _EPS), tf, inf)
    if kind == "sphere":
        b = (o * d).sum(1)
        c = (o * o).sum(1) - size[0] ** 2
        disc = b * b - c
        t = -b - torch.sqrt(disc.clamp_min(0))
        return torch.where((disc >= 0) & (t > _EPS), t, inf)
    if kind == "cylinder":
        r, hh = size[0], size[1]
        a = d[:, 0] ** 2 + d[:, 2] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 2] * d[:, 2]
        c = o[:, 0] ** 2 + o[:, 2] ** 2 - r * r
        disc = b * b - a * c
        ts = (-b - torch.sqrt(disc.clamp_min(0))) / a.clamp_min(1e-12)
        ys = o[:, 1] + ts * d[:, 1]
        t_side = torch.where((disc >= 0) & (a > 1e-12) & (ts > _EPS) & (ys.abs() <= hh), ts, inf)
        dy = torch.where(d[:, 1].abs() < 1e-12, torch.full_like(d[:, 1], 1e-12), d[:, 1])
        best = t_side
        for cap in (hh, -hh):
            tc = (cap - o[:, 1]) / dy
            px, pz = o[:, 0] + tc * d[:, 0], o[:, 2] + tc * d[:, 2]
            ok = (tc > _EPS) & (px * px + pz * pz <= r * r)
            best = torch.minimum(best, torch.where(ok, tc, inf))
        return best
    if kind == "plane":
        dy = torch.where(d[:, 1].abs() < 1e-12, torch.full_like(d[:, 1], 1e-12), d[:, 1])
        t = -o[:, 1] / dy
        px, pz = o[:, 0] + t * d[:, 0], o[:, 2] + t * d[:, 2]
        return torch.where((t > _EPS) & (px.abs() <= size[0]) & (pz.abs() <= size[2]), t, inf)
    raise ValueError(f"unknown primitive kind {kind!r}")


def _surface(prim: Primitive, size: Tensor, p: Tensor, d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Local normal (M, 3), surface uv (M, 2) in metres and a face id (M,) at local hit points."""
    n = torch.zeros_like(p)
    face = torch.zeros(p.shape[0], dtype=torch.int64, device=p.device)
    if prim.kind in ("box", "room"):
        rel = (p / size).abs()
        ax = rel.argmax(dim=1)
        sgn = torch.sign(p.gather(1, ax[:, None]))[:, 0]
        n.scatter_(1, ax[:, None], sgn[:, None])
        if prim.kind == "room":
            n = -n
        # uv: the two coordinates other than the normal axis
        u = torch.where(ax == 0, p[:, 2], p[:, 0])
        v = torch.where(ax == 1, p[:, 2], p[:, 1])
        uv = torch.stack([u, v], -1)
        face = ax * 2 + (sgn > 0).long()
    elif prim.kind == "sphere":
        n = p / size[0]
        az = torch.atan2(p[:, 2], p[:, 0])
        uv = torch.stack([az * size[0], p[:, 1]], -1)
    elif prim.kind == "cylinder":
        r, hh = size[0], size[1]
        on_cap = p[:, 1].abs() >= hh - 1e-4
        side_n = torch.stack([p[:, 0] / r, torch.zeros_like(p[:, 0]), p[:, 2] / r], -1)
        cap_n = torch.stack([torch.zeros_like(p[:, 0]), torch.sign(p[:, 1]), torch.zeros_like(p[:, 0])], -1)
        n = torch.where(on_cap[:, None], cap_n, side_n)
        az = torch.atan2(p[:, 2], p[:, 0])
        uv = torch.where(on_cap[:, None], p[:, [0, 2]], torch.stack([az * r, p[:, 1]], -1))
    else:  # plane: two-sided, face the ray
        n[:, 1] = torch.where(d[:, 1] > 0, -1.0, 1.0)
        uv = p[:, [0, 2]]
    return n, uv, face


def _texture_for(prim: Primitive, face: Tensor, uv: Tensor) -> Tensor:
    tex = prim.texture
    if prim.kind != "room":
        return eval_texture(tex, uv)
    out = eval_texture(tex, uv)
    for key, fid in (("floor", 2), ("ceiling", 3)):  # room faces: y- is the floor, y+ the ceiling
        if key in tex:
            m = face == fid
            if bool(m.any()):
                out[m] = eval_texture(tex[key], uv[m])
    return out


def _frame(prim: Primitive, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """(R local-to-world, centre, size) of ``prim`` as float32 tensors on ``device``."""
    return (torch.tensor(prim.rot, dtype=torch.float32, device=device),
            torch.tensor(prim.center, dtype=torch.float32, device=device),
            torch.tensor(prim.size, dtype=torch.float32, device=device))


def _occluded(scene: Scene, p: Tensor, n: Tensor, d: Tensor, max_t: Tensor | None, skip_room: bool) -> Tensor:
    """(M,) bool: the shadow rays from p (offset along n) in unit directions d hit a primitive
    closer than ``max_t`` (None: any distance)."""
    o = p + n * 1e-3
    hit = torch.zeros_like(d[:, 0], dtype=torch.bool)
    for prim in scene.primitives:
        if skip_room and prim.kind == "room":
            continue
        R, c, size = _frame(prim, d.device)
        t = _intersect(prim.kind, size, (o - c) @ R, d @ R)
        hit |= torch.isfinite(t) if max_t is None else (t < max_t)
    return hit


def _gloss(scene: Scene, k: int) -> tuple[float, float]:
    """(strength, exponent) of primitive k's highlight, fixed by the scene seed and k."""
    r = np.random.default_rng([int(scene.seed) & 0x7FFFFFFF, 7919, k])
    if scene.primitives[k].kind == "room" or r.random() < 0.35:
        return float(r.uniform(0.0, 0.08)), float(r.uniform(4, 12))  # matte
    return float(r.uniform(0.15, 0.6)), float(r.uniform(12, 80))


def _shade(scene: Scene, albedo: Tensor, n: Tensor, p: Tensor, view: Tensor | None = None,
           gloss: tuple[float, float] | None = None) -> Tensor:
    """Lambertian (+ with ``view`` (M, 3) unit directions towards the eye: cast shadows and a
    Blinn-Phong highlight of ``gloss`` = (strength, exponent))."""
    dev = albedo.device
    shaded = view is not None
    light = torch.tensor(scene.ambient, dtype=torch.float32, device=dev).expand_as(albedo).clone()
    spec = torch.zeros_like(albedo)

    def add(dl: Tensor, col: Tensor, scale: Tensor, vis: Tensor | None) -> None:
        nonlocal light, spec
        lam = (n * dl).sum(1, keepdim=True).clamp_min(0) * scale
        if vis is not None:
            lam = lam * vis[:, None]
        light = light + lam * col
        if shaded and gloss is not None and gloss[0] > 0:
            h = dl + view
            h = h / h.norm(dim=1, keepdim=True).clamp_min(1e-6)
            sp = (n * h).sum(1, keepdim=True).clamp_min(0) ** gloss[1] * gloss[0] * scale
            sp = sp * ((n * dl).sum(1, keepdim=True) > 0)
            if vis is not None:
                sp = sp * vis[:, None]
            spec = spec + sp * col

    for dvec, col in scene.lights:
        dl = torch.tensor(dvec, dtype=torch.float32, device=dev).expand_as(n)
        dl = dl / dl.norm(dim=1, keepdim=True).clamp_min(1e-6)
        vis = None
        if shaded:
            vis = (~_occluded(scene, p, n, dl, None, skip_room=scene.kind == "room")).float()
        add(dl, torch.tensor(col, dtype=torch.float32, device=dev), torch.ones_like(n[:, :1]), vis)
    if scene.point_light is not None:
        pos, col, rad = scene.point_light
        v = torch.tensor(pos, dtype=torch.float32, device=dev) - p
        dist = v.norm(dim=1, keepdim=True).clamp_min(1e-6)
        fall = 1.0 / (1.0 + (dist / rad) ** 2)
        vis = None
        if shaded:
            vis = (~_occluded(scene, p, n, v / dist, dist[:, 0] - 2e-3, skip_room=False)).float()
        add(v / dist, torch.tensor(col, dtype=torch.float32, device=dev), fall, vis)
    return (albedo * light + spec).clamp(0.0, 1.0)


def _bounding_radius(prim: Primitive) -> float:
    sz = prim.size
    if prim.kind == "room":
        return math.inf
    if prim.kind == "sphere":
        return float(sz[0])
    if prim.kind == "cylinder":
        return float(math.hypot(sz[0], sz[1]))
    if prim.kind == "plane":
        return float(math.hypot(sz[0], sz[2]))
    return float(math.sqrt(sz[0] ** 2 + sz[1] ** 2 + sz[2] ** 2))


def _visible_primitives(scene: Scene, cam: Cameras) -> list[Primitive]:
    """Primitives whose bounding sphere meets the view frustum (the rest cannot be hit)."""
    H, W = cam.height, cam.width
    corners = torch.tensor([[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]], dtype=torch.float64)
    K = cam.K[0].double()
    d = torch.stack(
        [
            (corners[:, 0] - K[0, 2]) / K[0, 0],
            (corners[:, 1] - K[1, 2]) / K[1, 1],
            torch.ones(4, dtype=torch.float64),
        ],
        -1,
    )
    normals = torch.linalg.cross(d, d.roll(-1, 0), dim=-1)
    normals = normals / normals.norm(dim=-1, keepdim=True)
    normals = torch.where((normals[:, 2:] < 0), -normals, normals)  # inward: the axis is inside
    w2c = cam.w2c[0].double()
    out = []
    for prim in scene.primitives:
        r = _bounding_radius(prim)
        if math.isinf(r):
            out.append(prim)
            continue
        c = w2c[:3, :3] @ torch.tensor(prim.center, dtype=torch.float64) + w2c[:3, 3]
        if float(c[2]) < -r or bool(((normals @ c) < -r).any()):
            continue
        out.append(prim)
    return out


def render_rays(
    scene: Scene, o: Tensor, d: Tensor, prims: list[Primitive] | None = None, *, style: str = "flat"
) -> tuple[Tensor, Tensor]:
    """Colour (M, 3) and hit distance (M,) (inf = sky) of world rays with origins o (M, 3) -- or
    one shared origin (1, 3), as for a pinhole camera -- and unit directions d (M, 3).
    ``style``: see the module doc (the per-view exposure of ``"shaded"`` is applied by
    :func:`render_views`)."""
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    index = {id(p): k for k, p in enumerate(scene.primitives)}
    dev = d.device
    prims = scene.primitives if prims is None else prims
    shared = o.shape[0] == 1
    locals_ = []
    t_best = torch.full_like(d[:, 0], math.inf)
    idx = torch.full_like(d[:, 0], -1, dtype=torch.int64)
    for k, prim in enumerate(prims):
        R, c, size = _frame(prim, dev)
        ol, dl = (o - c) @ R, d @ R  # world -> local: R^T x, as row vectors (ol is (1, 3) if shared)
        t = _intersect(prim.kind, size, ol, dl)
        closer = t < t_best
        t_best = torch.where(closer, t, t_best)
        idx = torch.where(closer, torch.full_like(idx, k), idx)
        locals_.append((R, c, size))
    rgb = torch.zeros_like(d)
    for k, prim in enumerate(prims):
        m = idx == k
        if not bool(m.any()):
            continue
        R, c, size = locals_[k]
        dm, tm = d[m], t_best[m, None]
        om = o if shared else o[m]
        dl = dm @ R
        pl = (om - c) @ R + tm * dl
        nl, uv, face = _surface(prim, size, pl, dl)
        nw = nl @ R.T
        albedo = _texture_for(prim, face, uv)
        if style == "shaded":
            rgb[m] = _shade(scene, albedo, nw, om + tm * dm, -dm, _gloss(scene, index.get(id(prim), k)))
        else:
            rgb[m] = _shade(scene, albedo, nw, om + tm * dm)
    sky = ~torch.isfinite(t_best)
    if bool(sky.any()):
        if scene.sky is None:
            rgb[sky] = 0.0
        else:
            zen = torch.tensor(scene.sky[0], dtype=torch.float32, device=dev)
            hor = torch.tensor(scene.sky[1], dtype=torch.float32, device=dev)
            w = d[sky, 1].clamp(0, 1)[:, None] ** 0.6
            rgb[sky] = hor * (1 - w) + zen * w
    return rgb, t_best


def render_views(
    scene: Scene,
    cameras: Cameras,
    *,
    device: str | torch.device | None = None,
    progress: bool = False,
    views_per_batch: int | None = None,
    style: str = "flat",
) -> Views:
    """Ray-cast every view of ``cameras``: RGB in [0, 1] and exact camera-z depth (0 on sky).

    One ray per pixel centre (no anti-aliasing, so the image is exactly the shaded surface
    point whose depth is stored). ``views_per_batch`` views are cast together (default: 1 on
    CPU, where one view already fills the cores, and all on other devices); a batch tests the
    union of its views' visible primitives, so the result does not depend on the batching.
    ``style``: ``"flat"`` or ``"shaded"`` (module doc); shaded views get an exposure gain drawn
    from the scene seed and the view index.
    """
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    if not isinstance(cameras, Cameras):
        raise ValueError(f"cameras must be a Cameras, got {type(cameras).__name__}")
    dev = torch.device(device) if device is not None else cameras.device
    cams = cameras.to(device=dev, dtype=torch.float32)
    H, W = cams.height, cams.width
    n = len(cams)
    vb = views_per_batch or (1 if dev.type == "cpu" else n)
    if vb < 1:
        raise InputError(f"views_per_batch must be positive, got {views_per_batch}")
    images = torch.empty(n, 3, H, W, dtype=torch.float32, device=dev)
    depths = torch.empty(n, H, W, dtype=torch.float32, device=dev)
    it = range(0, n, vb)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="rendering procedural views", unit=f"{vb} view(s)")
    for i0 in it:
        sel = list(range(i0, min(i0 + vb, n)))
        cam = cams[sel]
        d_cam = cam.camera_dirs().reshape(len(sel), -1, 3)  # unit
        c2w = cam.c2w
        d = torch.einsum("vij,vpj->vpi", c2w[:, :3, :3], d_cam).reshape(-1, 3)
        if len(sel) == 1:
            o = c2w[:, :3, 3]  # (1, 3): one origin for every ray of the view
            prims = _visible_primitives(scene, cam)
        else:
            o = c2w[:, None, :3, 3].expand(-1, H * W, -1).reshape(-1, 3)
            seen = [{id(p) for p in _visible_primitives(scene, cam[[k]])} for k in range(len(sel))]
            prims = [p for p in scene.primitives if any(id(p) in s_ for s_ in seen)]
        rgb, t = render_rays(scene, o, d, prims, style=style)
        z = torch.where(torch.isfinite(t), t * d_cam.reshape(-1, 3)[:, 2], torch.zeros_like(t))
        img = rgb.reshape(len(sel), H, W, 3).permute(0, 3, 1, 2)
        if style == "shaded":
            gain = torch.tensor([np.random.default_rng([int(scene.seed) & 0x7FFFFFFF, 104729, i]).uniform(
                math.log(0.8), math.log(1.25)) for i in sel], dtype=torch.float32, device=dev).exp()
            img = (img * gain.view(-1, 1, 1, 1)).clamp(0.0, 1.0)
        images[sel] = img
        depths[sel] = z.reshape(len(sel), H, W)
    meta = {
        "dataset": "procedural",
        "scene_kind": scene.kind,
        "seed": scene.seed,
        "generator_version": GENERATOR_VERSION,
        "style": style,
    }
    return Views(images, cameras.to(device=dev), depths, [f"frame_{i:05d}" for i in range(n)], meta)


def procedural_views(
    seed: int = 0,
    n_views: int = 8,
    height: int = 224,
    width: int = 448,
    kind: str = "room",
    trajectory: str = "video",
    *,
    cache_dir: str | Path | None = None,
    device: str | torch.device | None = None,
    style: str = "flat",
) -> Views:
    """Scene ``make_scene(seed, kind)`` rendered along ``make_trajectory(..., trajectory)`` in
    ``style`` (module doc).

    With ``cache_dir`` the result is stored there (safetensors) and read back on the next call
    with the same arguments.
    """
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / (
            f"procedural_v{GENERATOR_VERSION}_{kind}_{trajectory}_s{seed}_n{n_views}_"
            f"{height}x{width}{'' if style == 'flat' else '_' + style}.safetensors"
        )
        if path.is_file():
            return Views.load(path).to(device)
    scene = make_scene(seed, kind)
    cams = make_trajectory(scene, n_views, trajectory, height, width, seed=seed)
    views = render_views(scene, cams, device=device, style=style)
    views.meta["trajectory"] = trajectory
    if path is not None:
        views.save(path)
    return views
