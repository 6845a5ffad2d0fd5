"""Time to quality of refinement: the feed-forward scene as a start against 3DGS's starts from scratch.

    .venv/bin/python bench/refine.py --scenes data/pathtraced --procedural room:2,object:2,outdoor:2 \\
        --out runs/bench_refine                     # all starts, R, 300 / 1000 steps
    .venv/bin/python bench/refine.py --table runs/bench_refine   # table.md and curves.png again

Every scene: 8 input views and 8 held-out test views at 224 px (the path-traced set's own split;
procedural scenes: the even and the odd views of a 16-frame video trajectory, seeds from
``--seed-base``, never used for training). Starts, each refined with the same
:class:`voxeltto.refine.RefineConfig` (renderer ``--mode``):

* ``ff``: the posed feed-forward scene (``voxeltto reconstruct --cameras``: TTO, the bundled tiny
  weights, 112 px), refined against the inputs at 224 px, cameras fixed;
* ``ff+recolor``: the same scene, its colours first re-estimated from the input views
  (``RefineConfig.recolor``);
* ``unposed``: the unposed feed-forward scene, refined with its cameras (pose correction on); the
  test views are placed by first-camera alignment of the refined input cameras to the true ones;
* ``oracle``: the geometry oracle's feed-forward scene (true depth and cameras into the voxel head),
  the bound of the start;
* ``sparse``: 3DGS's usual start, a stand-in for a COLMAP model: the true depth at feature-like
  pixels of the input views (the strongest local maxima of the Harris response, 3 px apart),
  ~10 k points subsampled, colours from the images, 3DGS's initial scales and opacity 0.1;
* ``random``: 3DGS's random start: 10 k points uniform in the bounding box of the true surface
  points of the input views, random colours.

At steps 0, 50, 100, ... of each run: test-view PSNR, SSIM and AbsRel (rendered depth against the
true depth, no scale fit; unposed: in the true units through the alignment's scale), the
optimisation seconds so far (evaluation excluded) and the Gaussian count. ``results.json`` is
written after every run (a run already there is not repeated), ``table.md`` and ``curves.png`` at
the end. One torch thread (``--threads``); numba's threads follow it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

STARTS = ("ff", "ff+recolor", "unposed", "oracle", "sparse", "random")
ROW_NAMES = (*STARTS, *(f"{s}-V" for s in STARTS))
MARKS = (0, 50, 100, 200, 300, 500, 1000)


def _scenes(args):
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views
    from voxeltto.data.views import Views

    if args.scenes:
        for d in sorted(p for p in Path(args.scenes).iterdir() if (p / "views.safetensors").is_file()):
            v = Views.load(d / "views.safetensors")
            yield (f"pt_{d.name}", str(v.meta.get("kind", d.name.split("_")[0])), v,
                   [int(i) for i in v.meta["input_views"]], [int(i) for i in v.meta["test_views"]])
    if args.procedural:
        for k, part in enumerate(args.procedural.split(",")):
            kind, cnt = part.split(":")
            for j in range(int(cnt)):
                seed = args.seed_base + 1000 * k + j
                sc = make_scene(seed, kind)
                v = render_views(sc, make_trajectory(sc, 16, "video", 224, 224, seed=seed))
                yield f"proc_{kind}_{seed}", kind, v, list(range(0, 16, 2)), list(range(1, 16, 2))


def harris_points(views, n: int, seed: int = 0):
    """(points (M, 3), colours (M, 3)): the true depth lifted at the strongest Harris corners of each
    view (local maxima in 7x7 windows), ~``n`` in all, subsampled at random."""
    import torch
    import torch.nn.functional as F

    from voxeltto.core.geometry import backproject_depth

    grey = views.images.mean(1, keepdim=True)
    kx = torch.tensor([[[[-1.0, 0, 1], [-2, 0, 2], [-1, 0, 1]]]]) / 8
    gx = F.conv2d(grey, kx, padding=1)
    gy = F.conv2d(grey, kx.transpose(-1, -2), padding=1)
    box = torch.ones(1, 1, 5, 5) / 25
    sxx, syy, sxy = (F.conv2d(t, box, padding=2) for t in (gx * gx, gy * gy, gx * gy))
    r = (sxx * syy - sxy * sxy - 0.05 * (sxx + syy) ** 2)[:, 0]
    peak = (r == F.max_pool2d(r[:, None], 7, 1, 3)[:, 0]) & (r > 0) & (views.depths > 0)
    pts = backproject_depth(views.depths, views.cameras.K, views.cameras.w2c)
    cols = views.images.permute(0, 2, 3, 1)
    score = torch.where(peak, r, torch.full_like(r, -1.0))
    per_view = max(1, (2 * n) // len(views))
    keep = torch.zeros_like(peak)
    for i in range(len(views)):
        idx = score[i].flatten().topk(per_view).indices
        ok = score[i].flatten()[idx] > 0
        keep[i].view(-1)[idx[ok]] = True
    p, c = pts[keep], cols[keep]
    g = torch.Generator().manual_seed(seed)
    if len(p) > n:
        sel = torch.randperm(len(p), generator=g)[:n]
        p, c = p[sel], c[sel]
    return p, c


def _evaluator(test, posed: bool, gt_inputs, mode: str):
    """on_point for refine(): test PSNR / SSIM / AbsRel of the scene so far."""
    import torch

    from voxeltto.core import Cameras
    from voxeltto.metrics import align_poses, depth_metrics, psnr, ssim
    from voxeltto.render import render

    def on_point(step, g, cams):
        tc, s = test.cameras, 1.0
        if not posed:
            _, sim = align_poses(cams, gt_inputs.cameras, "first_camera")  # model -> user
            tc = Cameras(sim.inverse().apply_w2c(tc.w2c.double()).float(), tc.K, tc.height, tc.width)
            s = float(sim.s)
        rgb, dep = [], []
        with torch.no_grad():
            for i in range(len(tc)):
                out = render(g, tc[i], mode=mode)
                rgb.append(out.rgb.clamp(0, 1))
                d = out.depth if out.valid is None else torch.where(out.valid, out.depth, 0.0)
                dep.append(d * s)
        rgb, dep = torch.cat(rgb), torch.cat(dep)
        d = depth_metrics(dep.double(), test.depths.double())
        return {"PSNR": float(psnr(rgb, test.images, reduction="mean")),
                "SSIM": float(ssim(rgb, test.images, reduction="mean")), "AbsRel": float(d["abs_rel"])}

    return on_point


def _start(name: str, views, inp, test, backend, args):
    """(Gaussians, cameras at 224 px, posed) of one start; the reconstruct seconds."""

    from voxeltto.cli.demo import GroundTruthDepthBackend
    from voxeltto.pipeline import ReconstructOptions, reconstruct
    from voxeltto.pipeline.sizing import input_size_cameras
    from voxeltto.refine import gaussians_from_points, random_points

    t0 = time.perf_counter()
    if name in ("ff", "ff+recolor", "unposed", "oracle"):
        v = inp.select(list(range(len(inp))))
        v.meta = {**inp.meta, "has_cameras": name != "unposed"}
        opts = ReconstructOptions(progress=False)
        if name == "oracle":
            small = v.resize(112, 112)
            bk = GroundTruthDepthBackend(backend.model, small.depths).prepare(small.cameras)
            rec = reconstruct(small, opts, backend=bk)
            cams = rec.cameras.resize(224, 224)
        else:
            rec = reconstruct(v, opts, backend=backend)
            cams = input_size_cameras(rec.cameras, rec.summary["sizing"])
        return rec.gaussians, cams, name != "unposed", time.perf_counter() - t0
    if name == "sparse":
        p, c = harris_points(inp, args.points, seed=args.seed)
    else:
        pts = inp.depths > 0
        from voxeltto.core.geometry import backproject_depth

        allp = backproject_depth(inp.depths, inp.cameras.K, inp.cameras.w2c)[pts]
        p, c = random_points(args.points, allp.amin(0), allp.amax(0), seed=args.seed)
    return gaussians_from_points(p, c, sh_degree=2), inp.cameras, True, time.perf_counter() - t0


def run(args) -> None:
    import torch

    torch.set_num_threads(args.threads)
    os.environ.setdefault("NUMBA_NUM_THREADS", str(args.threads))
    from voxeltto.pipeline import load_backend
    from voxeltto.refine import RefineConfig, refine

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "results.json"
    results = json.loads(res_path.read_text()) if res_path.is_file() else []
    done = {(r["scene"], r["start"] if r["mode"] == "R" else r["start"][:-2]) for r in results
            if r["mode"] == args.mode}
    backend = load_backend("tiny", None)
    starts = args.starts.split(",")
    only = None if not args.only else set(args.only.split(","))
    for scene, kind, views, ii, tt in _scenes(args):
        if only is not None and scene not in only:
            continue
        inp, test = views.select(ii), views.select(tt)
        inp.meta = {**inp.meta, "has_cameras": True}
        for start in starts:
            if (scene, start) in done:
                continue
            g, cams, posed, t_start = _start(start, views, inp, test, backend, args)
            feed_forward = start in ("ff", "ff+recolor", "unposed", "oracle")
            steps = args.steps_ff if feed_forward else args.steps_scratch
            cfg = RefineConfig(steps=steps, render_mode=args.mode, eval_every=50, seed=args.seed,
                               depth_weight=args.depth_weight if feed_forward else 0.0,
                               recolor=start == "ff+recolor")
            t0 = time.perf_counter()
            r = refine(g, inp.images, cams, cfg, posed=posed, progress=False,
                       on_point=_evaluator(test, posed, inp, args.mode))
            row = {"scene": scene, "kind": kind, "start": start if args.mode == "R" else f"{start}-V",
                   "mode": args.mode, "steps": steps,
                   "start_seconds": round(t_start, 2), "wall_seconds": round(time.perf_counter() - t0, 2),
                   "depth_weight": cfg.depth_weight, "curve": r.curve, "density": r.density}
            results.append(row)
            res_path.write_text(json.dumps(results, indent=1))
            c0, c1 = r.curve[0], r.curve[-1]
            print(f"{scene} {start}: PSNR {c0['PSNR']:.2f} -> {c1['PSNR']:.2f} at {c1['step']} steps "
                  f"({c1['seconds']:.0f} s), AbsRel {c0['AbsRel']:.3f} -> {c1['AbsRel']:.3f}", flush=True)
    table(out)


def _at(curve, step, key="PSNR"):
    for row in curve:
        if row["step"] == step:
            return row[key]
    return None


def _steps_to(curve, value):
    """First curve step whose PSNR reaches ``value`` (None: never)."""
    for row in curve:
        if row["PSNR"] >= value:
            return row["step"]
    return None


def table(out: Path) -> None:
    results = json.loads((out / "results.json").read_text())
    by = {}
    for r in results:
        by.setdefault((r["scene"], r["start"]), r)
    scenes = sorted({(r["kind"], r["scene"]) for r in results})
    starts = [s for s in ROW_NAMES if any(k[1] == s for k in by)]
    groups = [("path-traced", [s for k, s in scenes if s.startswith("pt_")])]
    for kind in sorted({k for k, _ in scenes}):
        groups.append((f"procedural {kind}", [s for k, s in scenes if k == kind and s.startswith("proc_")]))
    groups = [(n, ss) for n, ss in groups if ss]

    def mean(vals):
        vals = [v for v in vals if v is not None and math.isfinite(v)]
        return sum(vals) / len(vals) if vals else None

    def f(v, d=2):
        return "-" if v is None else f"{v:.{d}f}"

    lines = ["| scenes | start | " + " | ".join(f"PSNR @{m}" for m in MARKS) + " | AbsRel @0 | AbsRel @300 | "
             "s @300 |", "|---|---|" + "---|" * (len(MARKS) + 3)]
    for name, ss in groups:
        for st in starts:
            rows = [by[(s, st)] for s in ss if (s, st) in by]
            if not rows:
                continue
            cells = [f(mean([_at(r["curve"], m) for r in rows])) for m in MARKS]
            lines.append(f"| {name} ({len(rows)}) | {st} | " + " | ".join(cells) + " | "
                         + f(mean([_at(r["curve"], 0, "AbsRel") for r in rows]), 3) + " | "
                         + f(mean([_at(r["curve"], 300, "AbsRel") for r in rows]), 3) + " | "
                         + f(mean([_at(r["curve"], 300, "seconds") for r in rows]), 0) + " |")
    lines += ["", "Steps the feed-forward start needs to reach the sparse start's PSNR at its last step "
                  "(per scene; ratio = those steps / the sparse run's steps):", "",
              "| scene | sparse PSNR @last | ff steps | ratio | ff - sparse @100 (dB) | ff +300 steps (dB) |",
              "|---|---|---|---|---|---|"]
    for _, s in scenes:
        if (s, "sparse") not in by or (s, "ff") not in by:
            continue
        sp, ff = by[(s, "sparse")]["curve"], by[(s, "ff")]["curve"]
        target = sp[-1]["PSNR"]
        k = _steps_to(ff, target)
        gain = None if _at(ff, 300) is None else _at(ff, 300) - _at(ff, 0)
        d100 = None if _at(ff, 100) is None or _at(sp, 100) is None else _at(ff, 100) - _at(sp, 100)
        ratio = "-" if k is None else f"{k / sp[-1]['step']:.3f}"
        reach = str(k) if k is not None else f"> {ff[-1]['step']}"
        lines.append(f"| {s} | {target:.2f} | {reach} | {ratio} | {f(d100)} | {f(gain)} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, len(groups), figsize=(4 * len(groups), 3.4), squeeze=False)
    for ax, (name, ss) in zip(axes[0], groups):
        for st in starts:
            rows = [by[(s, st)] for s in ss if (s, st) in by]
            if not rows:
                continue
            steps = sorted({row["step"] for r in rows for row in r["curve"]})
            ys = [mean([_at(r["curve"], k) for r in rows]) for k in steps]
            ax.plot([k for k, y in zip(steps, ys) if y is not None], [y for y in ys if y is not None],
                    label=st)
        ax.set_title(name)
        ax.set_xlabel("refine steps")
        ax.set_ylabel("test-view PSNR (dB)")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", help="a folder of path-traced scenes (views.safetensors each)")
    p.add_argument("--procedural", default="", help="kind:count,... e.g. room:2,object:2,outdoor:2")
    p.add_argument("--seed-base", type=int, default=8_100_000)
    p.add_argument("--starts", default=",".join(STARTS))
    p.add_argument("--only", help="comma-separated scene names (e.g. pt_room_0,proc_room_8100000)")
    p.add_argument("--mode", default="R", choices=("R", "V"))
    p.add_argument("--steps-ff", type=int, default=300, help="steps of the feed-forward starts")
    p.add_argument("--steps-scratch", type=int, default=1000, help="steps of the sparse and random starts")
    p.add_argument("--depth-weight", type=float, default=0.0,
                   help="RefineConfig.depth_weight of the ff starts")
    p.add_argument("--points", type=int, default=10_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="runs/bench_refine")
    p.add_argument("--table", metavar="DIR", help="only write the table and plot of DIR/results.json")
    args = p.parse_args(argv)
    if args.table:
        table(Path(args.table))
        return 0
    if not args.scenes and not args.procedural:
        p.error("pass --scenes and/or --procedural")
    run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
