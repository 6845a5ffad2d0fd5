"""Cost of the DTU surface metric of ``voxeltto eval`` (fusion + official Chamfer), on the CPU.

    .venv/bin/python bench/eval_dtu.py                      # 4 views at 189x252, 1 thread
    .venv/bin/python bench/eval_dtu.py --views 25 --height 378 --width 504   # a full DTU test row

Rendered depth is synthetic (a slanted plane 600 mm in front of cameras 60 mm apart, DTU's focal
length), the STL stand-in the same plane seen at twice the resolution. Timed, medians of
``--repeat`` after a warm-up: fusing the depth maps (:func:`fuse_rendered_depth`), the 0.2 mm
thinning alone, and the whole :func:`dtu_chamfer`; then the whole metric with ``stride`` 2 (every
second pixel each way) beside stride 1, as a ratio.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import median_time  # noqa: E402


def _views(n: int, h: int, w: int):
    from voxeltto.core import Cameras

    f = 1.81 * w
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=torch.float64).expand(n, 3, 3)
    w2c = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    w2c[:, 0, 3] = torch.linspace(-30, 30, n, dtype=torch.float64)
    cams = Cameras(w2c, K.clone(), h, w)
    # the plane z = 600 + 0.2 x in the world, ray-cast from camera centres (-t_x, 0, 0)
    u = (torch.arange(w, dtype=torch.float64) + 0.5 - w / 2) / f
    cx = -w2c[:, 0, 3]
    depth = (600.0 + 0.2 * cx)[:, None, None] / (1 - 0.2 * u)[None, None, :]
    return cams, depth.expand(n, h, w).clone()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--height", type=int, default=189)
    ap.add_argument("--width", type=int, default=252)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from voxeltto.eval.surface import fuse_rendered_depth
    from voxeltto.metrics.chamfer import DTUMask, dtu_chamfer, radius_downsample

    cams, depth = _views(args.views, args.height, args.width)
    alpha = torch.ones_like(depth)
    gcams, gdepth = _views(1, 2 * args.height, 2 * args.width)
    stl = fuse_rendered_depth(gdepth, torch.ones_like(gdepth), gcams).numpy()
    lo, hi = stl.min(0) - 1, stl.max(0) + 1
    res = 4.0
    mask = DTUMask(
        np.ones(tuple(int(v) for v in np.ceil((hi - lo) / res) + 1), bool),
        np.stack([lo, hi]),
        res,
        np.array([0.0, 0.0, 1.0, -1.0]),
    )

    pts = fuse_rendered_depth(depth, alpha, cams)
    t_fuse = median_time(lambda: fuse_rendered_depth(depth, alpha, cams), args.repeat)
    t_thin = median_time(lambda: radius_downsample(pts, 0.2), args.repeat)
    t_all = median_time(lambda: dtu_chamfer(fuse_rendered_depth(depth, alpha, cams), stl, mask), args.repeat)
    t_s2 = median_time(
        lambda: dtu_chamfer(fuse_rendered_depth(depth, alpha, cams, stride=2), stl, mask), args.repeat
    )
    r1 = dtu_chamfer(pts, stl, mask)
    r2 = dtu_chamfer(fuse_rendered_depth(depth, alpha, cams, stride=2), stl, mask)
    print(
        f"{args.views} views {args.height}x{args.width}: {len(pts)} fused points, {len(stl)} STL points, "
        f"{args.threads} thread(s)"
    )
    print("| step | median s |\n|---|---:|")
    print(f"| fuse rendered depth | {t_fuse:.3f} |")
    print(f"| 0.2 mm thinning ({len(pts)} -> {r1['n_downsampled']}) | {t_thin:.3f} |")
    print(f"| fuse + dtu_chamfer, stride 1 | {t_all:.3f} |")
    print(f"| fuse + dtu_chamfer, stride 2 | {t_s2:.3f} |")
    print(
        f"stride 2 / stride 1 time: {t_s2 / t_all:.2f}; overall {r1['overall']:.3f} vs {r2['overall']:.3f} mm"
    )


if __name__ == "__main__":
    main()
