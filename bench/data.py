"""Data-path timings: procedural frames/s at the training size, culling on/off side by side,
and the readers the trainer and CLI use.

    .venv/bin/python bench/data.py                  # 224x448, 4 frames per scene kind, CPU
    .venv/bin/python bench/data.py --frames 16 --device cuda

* Procedural rendering (``render_views``) per scene kind, frames/s at ``--size``; the same
  cameras rendered with frustum culling disabled, for the speed-up ratio (images are identical,
  see tests/test_data_procedural.py).
* COLMAP binary read of a model with ``--images`` images and 100k points, and the same in text.
* ``load_input`` of a folder of PNGs with a transforms.json.

Each figure is the median of ``--repeat`` runs after one warm-up.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from _common import median_time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, nargs=2, default=[224, 448])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--images", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from voxeltto.data import load_input, make_scene, make_trajectory, procedural, render_views
    from voxeltto.io.colmap import ColmapPoints, cameras_to_model, read_model, write_model
    from voxeltto.io.images import save_image
    from voxeltto.io.nerfstudio import write_transforms

    H, W = args.size
    print(f"device {args.device}, torch {torch.__version__}, threads {torch.get_num_threads()}, {H}x{W}")
    print("| case | time | frames/s | culling off | speed-up |")
    print("|---|---|---|---|---|")
    orig = procedural.raycast._visible_primitives
    for kind in ("room", "object", "outdoor"):
        scene = make_scene(0, kind)
        cams = make_trajectory(scene, args.frames, "video", H, W, seed=0)
        t_on = median_time(
            lambda scene=scene, cams=cams: render_views(scene, cams, device=args.device), args.repeat
        )
        procedural.raycast._visible_primitives = lambda s, c: s.primitives
        try:
            t_off = median_time(
                lambda scene=scene, cams=cams: render_views(scene, cams, device=args.device), args.repeat
            )
        finally:
            procedural.raycast._visible_primitives = orig
        print(
            f"| procedural {kind} ({len(scene.primitives)} prims), {args.frames} frames | {t_on:.3f} s | "
            f"{args.frames / t_on:.1f} | {args.frames / t_off:.1f} fps | {t_off / t_on:.2f}x |"
        )

    rng = np.random.default_rng(0)
    n = args.images
    scene = make_scene(1, "room")
    cams = make_trajectory(scene, n, "video", 480, 640, seed=1)
    P = 100_000
    pts = ColmapPoints(
        np.arange(1, P + 1),
        rng.normal(size=(P, 3)),
        rng.integers(0, 256, (P, 3)).astype(np.uint8),
        rng.uniform(0, 1, P),
        [rng.integers(0, n, size=(3, 2)) for _ in range(P)],
    )
    model = cameras_to_model(cams, [f"{i:05d}.jpg" for i in range(n)], points=pts)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        write_model(model, d / "bin", binary=True)
        write_model(model, d / "txt", binary=False)
        tb = median_time(lambda: read_model(d / "bin"), args.repeat)
        tt = median_time(lambda: read_model(d / "txt"), args.repeat)
        print(
            f"| COLMAP read, {n} images + 100k points, binary | {tb:.3f} s | | text {tt:.3f} s | "
            f"binary {tt / tb:.2f}x faster |"
        )
        v = render_views(make_scene(2, "object"), make_trajectory(make_scene(2, "object"), 16, "orbit", H, W))
        for i in range(16):
            save_image(d / "imgs" / f"{i:03d}.png", v.images[i])
        write_transforms(d / "imgs" / "transforms.json", v.cameras, [f"{i:03d}.png" for i in range(16)])
        tl = median_time(lambda: load_input(d / "imgs", d / "imgs" / "transforms.json"), args.repeat)
        print(f"| load_input 16 PNG {H}x{W} + transforms.json | {tl:.3f} s | {16 / tl:.1f} | | |")


if __name__ == "__main__":
    main()
