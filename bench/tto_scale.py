"""Cost of the depth-scale fit and the photometric depth refinement to the given cameras
(``voxeltto.tto.scale``, ``voxeltto.tto.refine``) beside TTO itself.

    .venv/bin/python bench/tto_scale.py --threads 1

For V procedural-room views (exact depth scaled by 0.3, so the fit has work to do) it times
``fit_depth_scale`` (global, colour votes) and ``fit_view_scales`` (per view), and, in the same
run on the same views, 20 TTO steps of the tiny preset's random VFM. The fit samples a fixed
number of pixels per view and compares each view with at most ``MAX_PARTNERS`` others, so its cost
grows with V, not V^2, and barely with the image size. The refinement sweeps every pixel
(41 candidates x at most ``MAX_PARTNERS`` partners), so it grows with V and the pixel count; it
is timed on the exact depth times a smooth per-pixel distortion (up to +-20 %), and the AbsRel
before / after shows what it recovers.
"""

from __future__ import annotations

import argparse

import torch

from _common import median_time
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.model import VoxelTTOConfig
from voxeltto.tto import run_tto
from voxeltto.tto.refine import refine_depth
from voxeltto.tto.scale import MAX_PARTNERS, fit_depth_scale, fit_view_scales
from voxeltto.vfm import DA3Net


def row(net, tto_cfg, n: int, h: int, w: int, repeat: int) -> str:
    """One table row: V = n views of the seed-1234 room at h x w."""
    scene = make_scene(1234, "room")
    v = render_views(scene, make_trajectory(scene, n, "video", h, w, seed=1234))
    d = v.depths * 0.3
    k = fit_depth_scale(d, v.cameras, images=v.images, w_depth=0.0)[0]
    tg = median_time(lambda: fit_depth_scale(d, v.cameras, images=v.images, w_depth=0.0), repeat)
    tv = median_time(lambda: fit_view_scales(d * k, v.cameras, images=v.images), repeat)
    tt = median_time(lambda: run_tto(net, v.images, v.cameras, cfg=tto_cfg), 1)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    bent = v.depths * torch.exp(0.2 * torch.cos(2.5 * (xx ** 2 + yy ** 2) + torch.arange(n)[:, None, None]))
    tr = median_time(lambda: refine_depth(bent, v.cameras, v.images), repeat)
    out, _ = refine_depth(bent, v.cameras, v.images)
    a0, a1 = _absrel(bent, v.depths), _absrel(out, v.depths)
    return (f"| {n} | {h}x{w} | {tg:.2f} | {tv:.2f} | {tr:.2f} | {tt:.2f} | {(tg + tv) / tt:.2f} "
            f"| {tr / tt:.2f} | {k:.3f} | {a0:.3f} -> {a1:.3f} |")


def _absrel(d, gt):
    ok = torch.isfinite(gt) & (gt > 0)
    return float(((d - gt).abs() / gt)[ok].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", nargs="+", type=int, default=[8, 16, 32])
    ap.add_argument("--sizes", nargs="+", default=["56x84", "112x168"])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = VoxelTTOConfig.preset("tiny")
    net = DA3Net(cfg.vfm).eval()
    tto_cfg = cfg.tto.replace(steps=20, progress=False, scale_fit="none")
    print(f"MAX_PARTNERS {MAX_PARTNERS}, torch threads {torch.get_num_threads()}")
    print("| views | HxW | global fit s | per-view fit s | refine s | 20 TTO steps s | fits / TTO "
          "| refine / TTO | scale (3.333) | refine AbsRel |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        h, w = (int(x) for x in size.split("x"))
        for n in args.views:
            print(row(net, tto_cfg, n, h, w, args.repeat), flush=True)


if __name__ == "__main__":
    main()
