"""The paper's head choices against ours (voxel-mean weighting, median solver) on held-out scenes.

    .venv/bin/python bench/paper_head.py --pathtraced data/pathtraced --procedural room:2,object:2,outdoor:2

1. ``head.voxel.weighting``: "sigmoid" (ours, voxel means weighted by 1 - 1/kappa) against "paper"
   (by kappa itself, § Network Architecture). Per scene the bundled tiny model reconstructs the
   8 input views posed (TTO 20 steps, ``voxeltto eval``'s ``tto`` setting) and unposed (``no-tto``),
   once per weighting; test-view PSNR and AbsRel of the V renders.
2. the V median: Newton-bisection to convergence (ours) against the paper's fixed bisection (12
   and 40 steps) on the posed scene of (1) with the default weighting: test-view AbsRel of the
   rendered median depth and the render's wall time per view (compiled CPU kernels, one thread).

Same scenes and seeds for every row (procedural seeds from ``--seed-base``, unseen in training).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from _common import add_held_out_args, held_out_scenes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_held_out_args(ap)
    ap.add_argument("--out", help="write the rows as JSON here")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from voxeltto.eval.protocols import ProtocolConfig, Setting, evaluate_scene
    from voxeltto.metrics import depth_metrics
    from voxeltto.pipeline import fit_views, load_backend, render_views

    backends = {w: load_backend("tiny", None, overrides=[f"head.voxel.weighting={w}"])
                for w in ("sigmoid", "paper")}
    cfg = ProtocolConfig(renderer="V", no_tto_align="umeyama_axes")  # the default protocol's
    rows, med = [], []
    print("| scene | weighting | setting | test PSNR | test AbsRel |\n|---|---|---|---|---|")
    for name, ctx, test in held_out_scenes(a):
        ctx, _ = fit_views(ctx, backends["sigmoid"])
        test, _ = fit_views(test, backends["sigmoid"])
        for w, be in backends.items():
            for st in (Setting("no-tto"), Setting("tto", tto_steps=20)):
                r = evaluate_scene(be, ctx, test, st, cfg)
                row = {"scene": name, "weighting": w, "setting": st.name, "psnr": r["test"]["psnr"],
                       "abs_rel": r["test"].get("abs_rel")}
                rows.append(row)
                print(f"| {name} | {w} | {st.name} | {row['psnr']:.2f} | {row['abs_rel']:.4f} |", flush=True)
        pred, _ = backends["sigmoid"].optimize(ctx.images, ctx.cameras, 20, progress=False)
        for steps in (0, 12, 40):
            render_views(pred.gaussians, test.cameras, "V", median_bisect=steps)  # warm (compile) once
            t0 = time.perf_counter()
            _, depth, _ = render_views(pred.gaussians, test.cameras, "V", median_bisect=steps)
            dt = (time.perf_counter() - t0) / len(test)
            m = depth_metrics(depth, test.depths.float())
            med.append({"scene": name, "bisect": steps, "abs_rel": float(m["abs_rel"]), "s_per_view": dt})
    print("\n| group | weighting | setting | scenes | test PSNR | test AbsRel |\n|---|---|---|---|---|---|")
    for group in ("pt/", "proc/"):
        for w in backends:
            for st in ("no-tto", "tto"):
                sel = [r for r in rows
                       if r["scene"].startswith(group) and r["weighting"] == w and r["setting"] == st]
                if sel:
                    p = sum(r["psnr"] for r in sel) / len(sel)
                    d = sum(r["abs_rel"] for r in sel) / len(sel)
                    print(f"| {group} | {w} | {st} | {len(sel)} | {p:.2f} | {d:.4f} |")
    print("\n| group | median | scenes | test AbsRel | s / view |\n|---|---|---|---|---|")
    for group in ("pt/", "proc/"):
        for steps in (0, 12, 40):
            sel = [r for r in med if r["scene"].startswith(group) and r["bisect"] == steps]
            if sel:
                label = "Newton (converged)" if steps == 0 else f"bisection {steps}"
                print(f"| {group} | {label} | {len(sel)} | {sum(r['abs_rel'] for r in sel) / len(sel):.4f} | "
                      f"{sum(r['s_per_view'] for r in sel) / len(sel):.3f} |")
    if a.out:
        Path(a.out).write_text(json.dumps({"weighting": rows, "median": med}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
