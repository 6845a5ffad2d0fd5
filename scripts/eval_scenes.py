"""Held-out-view quality of one or more weights on a set of scenes (issue 17's tables).

Every scene is split into input views (the model's input) and held-out test views (rendered from
their true cameras and scored); rows per weights:

* ``posed``: the preset's defaults with the input cameras (TTO, the preset's lift, its depth
  refinement), what ``voxeltto reconstruct --cameras`` runs;
* ``paper``: the same on the paper's route (``--route paper``, docs/paper_fidelity.md);
* ``unposed``: no cameras; the test views placed by first-camera alignment of the input trajectory;
* ``oracle``: the geometry oracle, true depth and cameras into the voxel head (the bound).

Scenes: ``--scenes DIR`` (folders holding ``views.safetensors``, e.g. the path-traced set of
``scripts/make_pathtraced.py``; the split from ``meta["input_views"] / meta["test_views"]``, else
even / odd views) or ``--procedural room:10,object:5,outdoor:5`` (generated, seeds from
``--seed-base``, never used for training: training clip seeds are drawn from a hash of the step).

    python scripts/eval_scenes.py --procedural room:10,object:5,outdoor:5 --size 112 \\
        --weights seeded=src/voxeltto/assets/weights/tiny.safetensors --weights trained=runs/x.safetensors \\
        --out runs/eval_procedural
    python scripts/eval_scenes.py --scenes data/pathtraced --weights trained=... --out runs/eval_pt

Writes ``results.json`` (every scene and row) and ``table.md`` (means per scene kind and overall;
"PSNR (surfaces)": over the pixels with ground-truth depth, where the oracle is a bound);
depth refinement and free-space filter as the route sets them (``--no-refine`` turns refinement off).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROWS = ("posed", "paper", "unposed", "oracle")


def _scenes(args):
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views
    from voxeltto.data.views import Views

    if args.scenes:
        for d in sorted(p for p in Path(args.scenes).iterdir() if (p / "views.safetensors").is_file()):
            v = Views.load(d / "views.safetensors")
            n = len(v)
            ii = v.meta.get("input_views") or list(range(0, n, 2))
            tt = v.meta.get("test_views") or list(range(1, n, 2))
            kind = str(v.meta.get("kind", d.name.split("_")[0]))
            yield d.name, kind, v, [int(i) for i in ii], [int(i) for i in tt]
        return
    k = 0
    for part in args.procedural.split(","):
        kind, cnt = part.split(":")
        for j in range(int(cnt)):
            seed = args.seed_base + 1000 * k + j
            sc = make_scene(seed, kind)
            cams = make_trajectory(sc, 16, "video", args.size, args.size, seed=seed)
            v = render_views(sc, cams, style=args.style)
            yield f"{kind}_{seed}", kind, v, list(range(0, 16, 2)), list(range(1, 16, 2))
        k += 1


def _run_row(row, backend, inputs, test, opts):
    from voxeltto.cli.demo import GroundTruthDepthBackend
    from voxeltto.metrics.image import psnr
    from voxeltto.pipeline import evaluate_views, reconstruct

    posed_in = inputs.select(list(range(len(inputs))))
    posed_in.meta = {**inputs.meta, "has_cameras": row != "unposed"}
    if row == "oracle":
        bk = GroundTruthDepthBackend(backend.model, posed_in.depths).prepare(posed_in.cameras)
        rec = reconstruct(posed_in, opts, backend=bk)
    else:
        rec = reconstruct(posed_in, opts, backend=backend)
    cams = inputs.cameras if row == "unposed" else None
    m, renders, _ = evaluate_views(rec, test, input_cameras=cams, renderer=opts.renderer)
    tto = rec.summary.get("tto") or {}
    out = {k: float(v) for k, v in m.items()}
    if test.depths is not None:  # on surface pixels only (sky / background has no depth, and the
        # geometry oracle lifts none there, so its full-image PSNR is no bound on those pixels)
        fg = test.depths.cpu() > 0
        out["PSNR_fg"] = float(psnr(renders, test.images.float().cpu(), mask=fg, reduction="mean"))
    for key in ("rot_err_deg", "trans_err"):
        if isinstance(tto.get(key), (list, tuple)) and tto[key]:
            out[key] = float(tto[key][-1])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenes", help="folder of scene folders with views.safetensors")
    src.add_argument("--procedural", help="kind:count,... generated procedural scenes")
    p.add_argument("--seed-base", type=int, default=920_000)
    p.add_argument("--size", type=int, default=112, help="procedural scenes' side in pixels")
    p.add_argument("--style", default="flat", help="procedural shading style (flat / shaded)")
    p.add_argument("--weights", action="append", required=True, metavar="LABEL=SPEC")
    p.add_argument("--rows", default=",".join(ROWS))
    p.add_argument("--tto-steps", type=int, default=20)
    p.add_argument("--renderer", default="V", choices=("V", "R"))
    p.add_argument("--no-refine", action="store_true", help="depth refinement off in every row")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--limit", type=int, default=None, help="only the first N scenes")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="model config override for every weights, e.g. tto.refine_span=5.0 (repeatable)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from voxeltto.pipeline import ReconstructOptions, load_backend

    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    bad = [r for r in rows if r not in ROWS]
    if bad:
        p.error(f"--rows: unknown {bad}; expected {ROWS}")
    weights = [w.split("=", 1) for w in args.weights]
    backends = {}
    for label, spec in weights:
        backends[(label, "default")] = load_backend("tiny", spec, "cpu", overrides=args.override)
        if "paper" in rows:
            backends[(label, "paper")] = load_backend("tiny", spec, "cpu", overrides=args.override,
                                                      route="paper")
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for i, (name, kind, views, ii, tt) in enumerate(_scenes(args)):
        if args.limit is not None and i >= args.limit:
            break
        inputs, test = views.select(ii), views.select(tt)
        for label, spec in weights:
            for row in rows:
                route = "paper" if row == "paper" else "default"
                opts = ReconstructOptions(preset="tiny", weights=spec, tto_steps=args.tto_steps,
                                          renderer=args.renderer, progress=False, route=route,
                                          depth_refine=False if args.no_refine else None)
                t0 = time.perf_counter()
                m = _run_row(row, backends[(label, route)], inputs, test, replace(opts))
                m["seconds"] = time.perf_counter() - t0
                results.append({"scene": name, "kind": kind, "weights": label, "row": row, **m})
                print(f"{name:>18} {label:>8} {row:>8}  PSNR {m['PSNR']:6.2f}  SSIM {m['SSIM']:.3f}  "
                      f"AbsRel {m.get('AbsRel', float('nan')):.3f}  ({m['seconds']:.0f} s)", flush=True)
        (out_dir / "results.json").write_text(json.dumps({"args": vars(args), "results": results}, indent=1))
    (out_dir / "table.md").write_text(table(results))
    print(table(results))
    return 0


def table(results) -> str:
    kinds = sorted({r["kind"] for r in results}) + ["all"]
    labels = list(dict.fromkeys(r["weights"] for r in results))
    rows = list(dict.fromkeys(r["row"] for r in results))
    lines = ["| kind | weights | row | scenes | test PSNR | PSNR (surfaces) | test SSIM | test AbsRel |",
             "|---|---|---|---|---|---|---|---|"]
    for kind in kinds:
        for label in labels:
            for row in rows:
                sel = [r for r in results if r["weights"] == label and r["row"] == row
                       and (kind == "all" or r["kind"] == kind)]
                if not sel:
                    continue

                def mean(key, sel=sel):
                    vals = [r[key] for r in sel if key in r]
                    return sum(vals) / len(vals) if vals else float("nan")

                lines.append(f"| {kind} | {label} | {row} | {len(sel)} | {mean('PSNR'):.2f} | "
                             f"{mean('PSNR_fg'):.2f} | {mean('SSIM'):.3f} | {mean('AbsRel'):.3f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
