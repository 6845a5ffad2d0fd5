"""The ray caster of procedural scenes: analytic intersections, procedural textures and the
shading of each style; :func:`render_views` renders cameras into :class:`~voxeltto.data.views.Views`."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from voxeltto.core import Cameras
from voxeltto.core.errors import InputError

from ..textures import eval_texture
from ..views import Views
from .scenes import GENERATOR_VERSION, Primitive, Scene

__all__ = ["STYLES", "render_rays", "render_views"]

STYLES = ("flat", "shaded")
_EPS = 1e-4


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
