"""Windowed against all-at-once on the same sequences: held-out PSNR, depth AbsRel, trajectory error.

    .venv/bin/python bench/long_quality.py                 # 3 rooms, 48 input + 8 test views, K=16, O=4

Per unseen procedural room (seeds 9001..), a 56-frame video-like trajectory at 56x84 (the tiny
preset's size) is ray-cast; every 7th frame is held out (8 test views), the other 48 are the
input. Each input set is reconstructed twice, all at once (``window=0``) and in windows, unposed
and posed (5 TTO steps), and scored on the held-out views (:func:`voxeltto.pipeline.evaluate_views`).
The unposed trajectory error is that of the predicted input cameras against the truth after the
first-camera Sim(3) alignment (:func:`voxeltto.metrics.pose_errors`). Unposed depth is up to
scale (the first-camera alignment's scale comes from the camera centres, which the tiny VFM does not
predict on its depth's scale), so AbsRel is also reported after one median scale per scene over
its test views (``AbsRel_med``).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.metrics import depth_metrics, pose_errors
from voxeltto.pipeline import ReconstructOptions, evaluate_views, load_backend, reconstruct


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[9001, 9002, 9003])
    ap.add_argument("--window", type=int, default=16)
    ap.add_argument("--overlap", type=int, default=4)
    ap.add_argument("--routes", nargs="+", default=["unposed", "posed"], choices=["unposed", "posed"])
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="model config override, e.g. tto.depth_refine=false (repeatable)")
    ap.add_argument("--json")
    a = ap.parse_args()
    torch.set_num_threads(1)
    backend = load_backend("tiny", None, overrides=a.override)
    rows = []
    for seed in a.seeds:
        scene = make_scene(seed, "room")
        views = render_views(scene, make_trajectory(scene, 56, "video", 56, 84, seed=seed))
        test_idx = list(range(3, 56, 7))
        inp = views.select([i for i in range(56) if i not in test_idx])
        test = views.select(test_idx)
        for posed in [r == "posed" for r in a.routes]:
            v = inp.select(list(range(len(inp))))
            v.meta = {**inp.meta, "has_cameras": posed}
            for window in (0, a.window):
                t0 = time.perf_counter()
                opt = ReconstructOptions(preset="tiny", tto_steps=5, renderer="V", progress=False,
                                         window=window, overlap=a.overlap)
                rec = reconstruct(v, opt, backend=backend)
                m, _, depth = evaluate_views(rec, test, input_cameras=None if posed else inp.cameras)
                # unposed depth is up to scale: also AbsRel after one median scale per scene
                med = depth_metrics(depth, test.depths.float(), scale="median")["abs_rel"]
                row = {"seed": seed, "posed": posed, "window": window, "PSNR": m["PSNR"],
                       "AbsRel": m["AbsRel"], "AbsRel_med": med, "seconds": time.perf_counter() - t0}
                if not posed:
                    e = pose_errors(rec.cameras, inp.cameras, align="first_camera")
                    row.update(rot_err_deg=e["rot_err_deg"]["mean"], trans_err=e["trans_err"]["mean"])
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("\n| route | mode | PSNR | AbsRel | AbsRel (median-scaled) | traj rot (deg) | traj trans |\n"
          "|---|---|---|---|---|---|---|")
    for posed in (False, True):
        for window in (0, a.window):
            rs = [r for r in rows if r["posed"] == posed and r["window"] == window]

            def mean(k, rs=rs):
                vals = [r[k] for r in rs if k in r]
                return sum(vals) / len(vals) if vals else float("nan")

            mode = "all at once" if window == 0 else f"windows K={window}, O={a.overlap}"
            route = "posed" if posed else "unposed"
            print(f"| {route} | {mode} | {mean('PSNR'):.2f} | {mean('AbsRel'):.3f} | "
                  f"{mean('AbsRel_med'):.3f} | "
                  f"{mean('rot_err_deg'):.2f} | {mean('trans_err'):.3f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
