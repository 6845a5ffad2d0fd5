"""Procedural scenes: the analytic primitives, the scene type and one builder per kind (room,
object, outdoor), deterministic by seed."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from voxeltto.core.errors import InputError

from ..textures import random_texture

__all__ = ["BUILDERS", "GENERATOR_VERSION", "PRIMITIVE_KINDS", "SCENE_KINDS", "Primitive", "Scene",
           "make_scene"]

SCENE_KINDS = ("room", "object", "outdoor")
GENERATOR_VERSION = 1  # bump when scenes or rendering change (invalidates disk caches)
PRIMITIVE_KINDS = ("box", "sphere", "cylinder", "plane", "room")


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


# one builder per kind, each drawing from the scene's generator in a fixed order
BUILDERS: dict[str, Callable[[np.random.Generator, int], Scene]] = {}


def make_scene(seed: int, kind: str = "room") -> Scene:
    """A random scene of ``kind`` ("room", "object" or "outdoor"), deterministic in (seed, kind)."""
    if kind not in SCENE_KINDS:
        raise InputError(f"unknown scene kind {kind!r}; expected one of {SCENE_KINDS}")
    rng = np.random.default_rng([int(seed), SCENE_KINDS.index(kind), 7919])
    return BUILDERS[kind](rng, int(seed))


def _room(rng: np.random.Generator, seed: int) -> Scene:
    """A room: an inside-out box, 4-8 objects on the floor, 1-3 paintings, a ceiling light."""
    prims: list[Primitive] = []
    placed: list[tuple[float, float, float]] = []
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
    return Scene(kind="room", seed=seed, primitives=prims, lights=lights, ambient=ambient, point_light=point,
                 sky=None, cam_center=cam_c, cam_extent=cam_e, focus=[0.0, 1.2, 0.0],
                 orbit_radius=(min(W, D) / 4 - 0.3, min(W, D) / 4 - 0.1), meta={"room_size": [W, H, D]})


def _object(rng: np.random.Generator, seed: int) -> Scene:
    """Objects on a ground plane under a sky, seen from an orbit."""
    prims: list[Primitive] = []
    placed: list[tuple[float, float, float]] = []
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
    return Scene(kind="object", seed=seed, primitives=prims, lights=lights, ambient=ambient, point_light=None,
                 sky=sky, cam_center=[0.0, 1.0, 0.0], cam_extent=[3.2, 0.6, 3.2], focus=[0.0, 0.4, 0.0],
                 orbit_radius=(2.6, 3.6), meta={})


def _outdoor(rng: np.random.Generator, seed: int) -> Scene:
    """Ground, sky, buildings / trees / rocks beside a clear corridor along z."""
    prims: list[Primitive] = []
    placed: list[tuple[float, float, float]] = []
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
    return Scene(kind="outdoor", seed=seed, primitives=prims, lights=lights, ambient=ambient,
                 point_light=None, sky=sky, cam_center=[0.0, 1.6, 0.0], cam_extent=[1.2, 0.2, 10.0],
                 focus=[0.0, 1.5, 12.0], orbit_radius=(0.5, 1.0), meta={})


BUILDERS.update(room=_room, object=_object, outdoor=_outdoor)
