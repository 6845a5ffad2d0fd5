"""The scene specs of each kind (room, object, outdoor), drawn from a seeded numpy generator."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .settings import KINDS
from .shapes import (
    _box,
    _cylinder,
    _diffuse,
    _free,
    _mat_diffuse,
    _mat_metal,
    _mat_plastic,
    _Material,
    _object_material,
    _quad,
    _sphere,
    _tex,
    _yaw_mat,
)
from .textures import (
    _jitter,
    _pick,
    _srgb_to_linear,
    tex_bark,
    tex_brick,
    tex_fabric,
    tex_facade,
    tex_foliage,
    tex_ground,
    tex_marble,
    tex_painting,
    tex_plaster,
    tex_solid,
    tex_street,
    tex_tiles,
    tex_wallpaper,
    tex_wood,
)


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
