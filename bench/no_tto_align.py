"""The no-TTO pose alignment: Umeyama on the camera centres (the paper's) against the pose-aware
fit on centres and camera axes, on the same unposed predictions of held-out scenes.

    .venv/bin/python bench/no_tto_align.py --pathtraced data/pathtraced --procedural room:2,object:2,outdoor:2

Per scene: the bundled tiny model predicts the input views unposed (no TTO) once; each alignment
then maps its frame onto the given cameras (``voxeltto.metrics.pose_errors``; ``ProtocolConfig
.no_tto_align``), and the test views are rendered through that mapping and scored (the "no-tto"
row of ``voxeltto eval``). Reported per scene and as means: rotation / translation error of the
input cameras, test PSNR, and which points the fit used (``align_note``).
"""

from __future__ import annotations

import argparse
import json
import sys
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
    from voxeltto.pipeline import fit_views, load_backend

    backend = load_backend("tiny", None)
    aligns = ("umeyama", "umeyama_axes", "first_camera")
    rows = []
    print("| scene | align | points | rot err (deg) | trans err | test PSNR |\n|---|---|---|---|---|---|")
    for name, ctx, test in held_out_scenes(a):
        ctx, _ = fit_views(ctx, backend)
        test, _ = fit_views(test, backend)
        for align in aligns:
            r = evaluate_scene(backend, ctx, test, Setting("no-tto"), ProtocolConfig(no_tto_align=align))
            row = {"scene": name, "align": align, "note": r["pose"].get("align_note"),
                   "rot": r["pose"]["rot_err_deg"]["mean"], "trans": r["pose"]["trans_err"]["mean"],
                   "psnr": r["test"]["psnr"]}
            rows.append(row)
            print(f"| {name} | {align} | {row['note']} | {row['rot']:.2f} | {row['trans']:.3f} | "
                  f"{row['psnr']:.2f} |", flush=True)
    for group in ("pt/", "proc/"):
        for align in aligns:
            sel = [r for r in rows if r["scene"].startswith(group) and r["align"] == align]
            if sel:
                m = {k: sum(r[k] for r in sel) / len(sel) for k in ("rot", "trans", "psnr")}
                print(f"| mean {group} ({len(sel)}) | {align} | | {m['rot']:.2f} | {m['trans']:.3f} | "
                      f"{m['psnr']:.2f} |")
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
