"""CLI / pipeline timings: the reconstruct stages of the real tiny model, and the overhead of what
the CLI adds around the model (staged atomic writes, report, viewer buffer, video encoding).

    .venv/bin/python bench/cli.py               # 4 views at 56x84, 100k Gaussians for the writers
    .venv/bin/python bench/cli.py --views 8 --gaussians 300000

Side by side in one run:
* ``write_reconstruction`` (everything into a staging folder, then renamed into place) vs the same
  files written straight into the output folder: the cost of atomicity;
* the viewer's 52-byte rows vs the 32-byte ``.splat`` records of ``io.splat`` for the same scene;
* GIF (Pillow) vs MP4 (imageio-ffmpeg, when installed) for the same fly-through frames.

Each figure is the median of ``--repeat`` runs after one warm-up. Model weights are random (the
timings do not depend on their values).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from _common import median_time


def random_gaussians(n: int, degree: int = 2, seed: int = 0):
    from voxeltto.core import Gaussians

    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    return Gaussians(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g),
                     0.01 + 0.02 * torch.rand(n, 3, generator=g), torch.rand(n, generator=g),
                     0.3 * torch.randn(n, k, 3, generator=g))


def bench_stages(n_views: int, h: int, w: int) -> list[str]:
    from voxeltto.data import procedural_views
    from voxeltto.pipeline import ReconstructOptions, load_backend, reconstruct

    views = procedural_views(0, n_views=n_views, height=h, width=w, kind="room")
    views.meta["has_cameras"] = True
    be = load_backend("tiny", "random")
    rows = []
    for posed, steps in ((False, 0), (True, 20)):
        v = views.select(list(range(len(views))))
        v.meta["has_cameras"] = posed
        rec = reconstruct(v, ReconstructOptions(tto_steps=steps, renderer="R", progress=False), backend=be)
        t = rec.summary["timings_s"]
        label = f"{'posed, TTO 20' if posed else 'unposed'}"
        rows.append(f"| {label} | {n_views}x{h}x{w} | {rec.summary['counts']['gaussians']} | "
                    f"{t.get('predict', 0):.2f} | {t.get('tto', 0):.2f} | {t.get('render', 0):.2f} | "
                    f"{t['total']:.2f} |")
    return rows


def bench_writes(n_views: int, h: int, w: int, n: int, repeat: int) -> list[str]:
    from voxeltto.core import Cameras, intrinsics_matrix
    from voxeltto.data.views import Views
    from voxeltto.io import colmap as colmap_io
    from voxeltto.io.cameras_json import write_cameras_json as save_cameras_json
    from voxeltto.io.media import colorize_depth, save_png
    from voxeltto.io.ply import write_ply
    from voxeltto.pipeline import Reconstruction, write_reconstruction
    from voxeltto.report import write_report

    g = random_gaussians(n)
    K = intrinsics_matrix(*(torch.full((n_views,), v) for v in (60.0, 60.0, w / 2, h / 2)))
    cams = Cameras(torch.eye(4).expand(n_views, 4, 4).clone(), K, h, w)
    imgs = torch.rand(n_views, 3, h, w)
    depth = 1 + torch.rand(n_views, h, w)
    views = Views(imgs, cams, None, [f"v{i}.png" for i in range(n_views)])
    rec = Reconstruction(views, True, g, cams, depth, depth + 1, imgs, depth, torch.ones_like(depth),
                         {"timings_s": {}, "counts": {"views": n_views}})
    root = Path(tempfile.mkdtemp())

    def staged():
        write_reconstruction(rec, root / "staged", progress=False)

    def direct():
        d = root / "direct"
        shutil.rmtree(d, ignore_errors=True)
        for sub in ("depth", "conf", "renders"):
            (d / sub).mkdir(parents=True)
        write_ply(d / "scene.ply", g)
        save_cameras_json(d / "cameras.json", cams, list(views.names))
        colmap_io.write_model(colmap_io.cameras_to_model(cams.to(dtype=torch.float64), list(views.names)),
                              d / "colmap", binary=False)
        for i in range(n_views):
            np.save(d / "depth" / f"v{i}.npy", depth[i].numpy())
            save_png(d / "depth" / f"v{i}.png", colorize_depth(depth[i]))
            np.save(d / "conf" / f"v{i}.npy", depth[i].numpy())
            save_png(d / "conf" / f"v{i}.png", colorize_depth(1 / depth[i], lo=0.0, hi=1.0))
            save_png(d / "renders" / f"v{i}.png", imgs[i])
            np.save(d / "renders" / f"v{i}_depth.npy", depth[i].numpy())
        write_report(d / "report.html", rec.summary, inputs=imgs, renders=imgs, depths=depth,
                     names=list(views.names))

    t_s, t_d = median_time(staged, repeat), median_time(direct, repeat)
    shutil.rmtree(root, ignore_errors=True)
    return [f"| write_reconstruction, {n} Gaussians + {n_views} views | {t_s * 1e3:.0f} ms | direct writes "
            f"{t_d * 1e3:.0f} ms | {t_s / t_d:.2f} |"]


def bench_viewer(n: int, repeat: int) -> list[str]:
    """The offline viewer page (Spark bundle inline, the scene inside as SPZ) against the scene's
    PLY bytes, the file ``voxeltto view`` serves as it is."""
    from voxeltto.viewer import scene_bytes, write_static_viewer

    g = random_gaussians(n)
    root = Path(tempfile.mkdtemp())
    t_v = median_time(lambda: write_static_viewer(root / "v.html", g), repeat)
    t_p = median_time(lambda: scene_bytes(g, "ply"), repeat)
    mb, ply_mb = (root / "v.html").stat().st_size / 2**20, len(scene_bytes(g, "ply")) / 2**20
    shutil.rmtree(root, ignore_errors=True)
    return [f"| viewer.html (SPZ inside, bundle 3 MB), {n} Gaussians ({mb:.1f} MiB) | {t_v * 1e3:.0f} ms | "
            f"PLY bytes ({ply_mb:.1f} MiB) {t_p * 1e3:.0f} ms | {t_v / t_p:.2f} |"]


def bench_video(frames: int, h: int, w: int, repeat: int) -> list[str]:
    from voxeltto.io import media

    x = torch.rand(frames, 3, h, w)
    root = Path(tempfile.mkdtemp())
    t_g = median_time(lambda: media.write_video(root / "a.gif", x), repeat)
    if media.video_encoder() is None:
        return [f"| GIF, {frames} frames {h}x{w} | {t_g * 1e3:.0f} ms | MP4: no encoder installed | - |"]
    t_m = median_time(lambda: media.write_video(root / "a.mp4", x), repeat)
    return [f"| GIF, {frames} frames {h}x{w} | {t_g * 1e3:.0f} ms | MP4 {t_m * 1e3:.0f} ms | "
            f"{t_g / t_m:.2f} |"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--height", type=int, default=56)
    ap.add_argument("--width", type=int, default=84)
    ap.add_argument("--gaussians", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-model", action="store_true", help="leave out the reconstruct stages")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if not a.skip_model:
        print("| run (tiny, random weights, R renderer) | views | Gaussians | predict s | TTO s | render s "
              "| total s |")
        print("|---|---|---|---|---|---|---|")
        print("\n".join(bench_stages(a.views, a.height, a.width)))
        print()
    print("| case | ours | side by side | ratio |")
    print("|---|---|---|---|")
    for rows in (bench_writes(a.views, a.height, a.width, a.gaussians, a.repeat),
                 bench_viewer(a.gaussians, a.repeat), bench_video(30, 112, 168, a.repeat)):
        print("\n".join(rows))


if __name__ == "__main__":
    main()
