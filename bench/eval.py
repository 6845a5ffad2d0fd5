"""Evaluation-protocol timings on the tiny model (random weights), side by side in one run.

    .venv/bin/python bench/eval.py                # 3 context + 2 test views at 56x84, 1 thread
    .venv/bin/python bench/eval.py --height 112 --width 168 --repeat 5

* where one scene's evaluation goes: reconstruct (no-TTO, TTO@k), render (V and R), RGB metrics,
  depth metrics, LPIPS-VGG (generated weights: the cost, not the value);
* the cost of the per-module timer (forward hooks) on a no-TTO prediction: with vs without hooks,
  interleaved, as a ratio.

Every figure is the median of ``--repeat`` runs after one warm-up.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from _common import median_time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=56)
    ap.add_argument("--width", type=int, default=84)
    ap.add_argument("--tto-steps", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from voxeltto.data import procedural_views
    from voxeltto.eval.options import make_backend
    from voxeltto.eval.protocols import Setting, reconstruct_setting
    from voxeltto.eval.runtime import model_timer
    from voxeltto.metrics import depth_metrics, rgb_metrics
    from voxeltto.metrics.lpips import LPIPSVGG
    from voxeltto.pipeline import render_views

    v = procedural_views(3, n_views=5, height=args.height, width=args.width, kind="room")
    ctx, test = v.select([0, 2, 4]), v.select([1, 3])
    be = make_backend("tiny", "random")
    torch.manual_seed(0)
    net = LPIPSVGG()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0, 0.05)
    rec = reconstruct_setting(be, ctx, Setting("tto", 0))
    g = rec.gaussians
    rgb, depth, _ = render_views(g, test.cameras, "R")
    r = args.repeat
    rows = [
        ("reconstruct no-TTO", median_time(lambda: reconstruct_setting(be, ctx, Setting("no-tto")), r)),
        (f"reconstruct TTO@{args.tto_steps}",
         median_time(lambda: reconstruct_setting(be, ctx, Setting("t", args.tto_steps)), r)),
        ("render 2 test views V", median_time(lambda: render_views(g, test.cameras, "V"), r)),
        ("render 2 test views R", median_time(lambda: render_views(g, test.cameras, "R"), r)),
        ("PSNR + SSIM (2 views)", median_time(lambda: rgb_metrics(rgb, test.images), r)),
        ("depth metrics (2 views)", median_time(lambda: depth_metrics(depth, test.depths, per_view=True), r)),
        ("LPIPS-VGG (2 views)", median_time(lambda: torch.no_grad()(net)(rgb, test.images), r)),
    ]
    print(f"tiny model, {len(ctx)} context + {len(test)} test views at {args.height}x{args.width}, "
          f"{len(g)} Gaussians, {args.threads} thread(s)")
    print("| stage | median s |\n|---|---:|")
    for name, t in rows:
        print(f"| {name} | {t:.4f} |")

    timer = model_timer(be.model)
    images = ctx.images

    def plain():
        be.predict(images)

    def hooked():
        with timer.active():
            be.predict(images)
        timer.take()

    plain()
    hooked()
    a, b = [], []
    for _ in range(max(5, 2 * r)):  # interleaved so load drift hits both alike
        t = time.perf_counter()
        plain()
        a.append(time.perf_counter() - t)
        t = time.perf_counter()
        hooked()
        b.append(time.perf_counter() - t)
    pa, pb = statistics.median(a), statistics.median(b)
    print(f"\nno-TTO predict: plain {pa:.4f} s, with module-timer hooks {pb:.4f} s, ratio {pb / pa:.3f}")


if __name__ == "__main__":
    main()
