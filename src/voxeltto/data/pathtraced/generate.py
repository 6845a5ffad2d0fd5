"""One scene rendered and written, the camera-convention self check, and the command line of
``scripts/make_pathtraced.py``."""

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

from voxeltto.core import Cameras
from voxeltto.data.views import Views
from voxeltto.io.atomic import atomic_write_text
from voxeltto.io.cameras_json import write_cameras_json
from voxeltto.io.images import save_image
from voxeltto.metrics import psnr

from .cameras import look_at, make_cameras
from .glue import (
    _to_mitsuba,
    _view_seed,
    choose_exposure,
    load_scene,
    render_depth,
    render_linear,
    scene_seed,
    setup_mitsuba,
)
from .scenes import make_scene_spec
from .settings import (
    DEFAULT_SEED_BASE,
    DEFAULT_SPP,
    FOCAL_FRACTION,
    GENERATOR,
    GENERATOR_VERSION,
    KINDS,
    MAX_DEPTH,
    VARIANT,
)
from .shapes import _quad
from .textures import linear_to_srgb


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    """:func:`voxeltto.metrics.psnr` of two (H, W, 3) images."""
    def img(x):
        return torch.from_numpy(np.asarray(x, np.float64)).permute(2, 0, 1)[None]

    return float(psnr(img(a), img(b), clip=False)[0])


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


def main(argv: list[str] | None = None, description: str | None = None) -> int:
    """The command line of ``scripts/make_pathtraced.py`` (``--help``)."""
    p = argparse.ArgumentParser(
        description=description or __doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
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
