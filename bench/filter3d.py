"""Any-resolution scenes: holes above the processed resolution, with and without the 3D filter.

    .venv/bin/python bench/filter3d.py --scenes data/pathtraced --out runs/bench_filter3d

Every path-traced scene: the posed feed-forward scene (bundled tiny weights, 8 input views, the
model at 112 px) rendered at its held-out test cameras at 1x, 2x and 4x the processed size
(112, 224, 448 px), as it is and with :func:`voxeltto.render.filter3d.fold` of the variances that
the input cameras at the processed size give (:func:`~voxeltto.render.filter3d.sampling_variance`).
Reported per scene and renderer: the hole fraction (alpha < 0.5 among the pixels inside the
scene's silhouette, i.e. with true depth) at each size, and the test-view PSNR at 1x against the
test images scaled to 112 px (area).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", required=True)
    p.add_argument("--out", default="runs/bench_filter3d")
    p.add_argument("--views", type=int, default=4, help="test views per scene")
    p.add_argument("--modes", default="V,R")
    args = p.parse_args(argv)
    import torch
    import torch.nn.functional as F

    torch.set_num_threads(1)
    from voxeltto.data.views import Views
    from voxeltto.metrics import psnr
    from voxeltto.pipeline import ReconstructOptions, load_backend, reconstruct
    from voxeltto.render import render
    from voxeltto.render.filter3d import fold, sampling_variance

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    backend = load_backend("tiny", None)
    rows = []
    for d in sorted(q for q in Path(args.scenes).iterdir() if (q / "views.safetensors").is_file()):
        v = Views.load(d / "views.safetensors")
        inp, test = v.select(v.meta["input_views"]), v.select(v.meta["test_views"][:args.views])
        inp.meta = {**inp.meta, "has_cameras": True}
        rec = reconstruct(inp, ReconstructOptions(progress=False), backend=backend)
        var = sampling_variance(rec.gaussians.means, rec.cameras)
        scenes = {"as decoded": rec.gaussians, "3D filter": fold(rec.gaussians, var)}
        valid224 = test.depths > 0
        for mode in args.modes.split(","):
            for name, g in scenes.items():
                row = {"scene": d.name, "mode": mode, "scene_kind": name, "gaussians": len(g)}
                for size in (112, 224, 448):
                    cams = test.cameras.resize(size, size)
                    mask = F.interpolate(valid224[:, None].float(), size=(size, size),
                                         mode="nearest")[:, 0] > 0.5
                    alphas, rgbs = [], []
                    with torch.no_grad():
                        for i in range(len(cams)):
                            o = render(g, cams[i], mode=mode)
                            alphas.append(o.alpha)
                            rgbs.append(o.rgb.clamp(0, 1))
                    alpha = torch.cat(alphas)
                    row[f"holes_{size}"] = float(((alpha < 0.5) & mask).sum() / mask.sum().clamp_min(1))
                    if size == 112:
                        gt = F.interpolate(test.images, size=(112, 112), mode="area")
                        row["psnr_112"] = float(psnr(torch.cat(rgbs), gt, reduction="mean"))
                rows.append(row)
                print(json.dumps(row), flush=True)
        (out / "results.json").write_text(json.dumps(rows, indent=1))
    lines = ["| renderer | scene | holes 1x | holes 2x | holes 4x | PSNR 1x |", "|---|---|---|---|---|---|"]
    for mode in args.modes.split(","):
        for name in ("as decoded", "3D filter"):
            rs = [r for r in rows if r["mode"] == mode and r["scene_kind"] == name]

            def m(k, rs=rs):
                return sum(r[k] for r in rs) / len(rs)

            lines.append(f"| {mode} | {name} | {100 * m('holes_112'):.2f} % | {100 * m('holes_224'):.2f} % | "
                         f"{100 * m('holes_448'):.2f} % | {m('psnr_112'):.2f} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
