"""Cost of the depth-scale fit to the given cameras (``voxeltto.tto.scale``) beside TTO itself.

    .venv/bin/python bench/tto_scale.py --threads 1

For V procedural-room views (exact depth scaled by 0.3, so the fit has work to do) it times
``fit_depth_scale`` (global, colour votes) and ``fit_view_scales`` (per view), and, in the same
run on the same views, 20 TTO steps of the tiny preset's random VFM. The fit samples a fixed
number of pixels per view and compares each view with at most ``MAX_PARTNERS`` others, so its cost
grows with V, not V^2, and barely with the image size.
"""

from __future__ import annotations

import argparse

import torch

from _common import median_time
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.model import VoxelTTOConfig
from voxeltto.tto import run_tto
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
    return f"| {n} | {h}x{w} | {tg:.2f} | {tv:.2f} | {tt:.2f} | {(tg + tv) / tt:.2f} | {k:.3f} |"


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
    print("| views | HxW | global fit s | per-view fit s | 20 TTO steps s | fits / TTO | scale (3.333) |")
    print("|---|---|---|---|---|---|---|")
    for size in args.sizes:
        h, w = (int(x) for x in size.split("x"))
        for n in args.views:
            print(row(net, tto_cfg, n, h, w, args.repeat), flush=True)


if __name__ == "__main__":
    main()
