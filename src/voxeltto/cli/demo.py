"""``voxeltto demo``: the embedded-default end-to-end run (what ``make demo`` runs).

A procedural room that no training run has seen (fixed seed) is ray-cast into 12 frames of a
video-like trajectory (56x84 by default: the bundled tiny VFM's training size); 8 are inputs and
4 are held back as test views. The scene is reconstructed three (or four) times and every result
is scored on the held-back views:

1. **unposed**: images only; the model predicts cameras, the test cameras are placed by the
   first-camera alignment of the input trajectories (the TTO convention);
2. **posed + TTO**: images and the true cameras; LoRA test-time optimization aligns the VFM,
   whose depth is then scaled to the given cameras (``voxeltto.tto.scale``), refined against them
   photometrically when the preset does so (``voxeltto.tto.refine``; ``tiny`` does) and lifted
   with them. With the refinement on, the posed run is repeated without it (``posed + TTO, no
   depth refine``) to show what it contributes;
3. **geometry oracle**: the true depth and cameras go straight into the voxel head (lift,
   voxelize, U-Net, self-splitting decoder) and the V renderer. This isolates the head and the
   renderer from the VFM, so it is meaningful even when the VFM is untrained.

Weights: the preset's bundled weights when they exist, else an untrained (seeded) model, and the
demo says so: then runs 1 and 2 show the plumbing and TTO's pose fit, not reconstruction quality.
Outputs (scene.ply, renders, depth, report.html per run, and ``demo_summary.json``) go to --out,
which must be new, empty or an earlier demo's output (replaced as a whole when the demo finished).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from voxeltto.core.errors import InputError
from voxeltto.render import RENDER_MODES

EPILOG = """examples:
  voxeltto demo                       # writes demo_out/
  voxeltto demo --out demo_seed11 --seed 11 --tto-steps 40
"""


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="run the built-in end-to-end demo on a procedural scene",
                       description=__doc__.split("\n\n")[1], epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--seed", type=int, default=1234, help="procedural scene seed (default: 1234, unseen)")
    p.add_argument("--preset", default="tiny", help="model preset (default: tiny)")
    p.add_argument("--weights", default=None,
                   help="weights file/folder/hub id (default: the preset's bundled weights, else untrained)")
    p.add_argument("--tto-steps", type=int, default=20, help="TTO steps for the posed run (default: 20)")
    p.add_argument("--size", default="56x84",
                   help="image size HxW, multiples of 14 (default: 56x84, the size the bundled tiny VFM was "
                        "trained at; other sizes change its patch grid)")
    p.add_argument("--renderer", default="V", choices=RENDER_MODES)
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


class GroundTruthDepthBackend:
    """A :class:`voxeltto.pipeline.Backend` whose depth and cameras are the ground truth.

    The model's VFM only supplies the patch features for the feature DPT; depth, confidence and
    cameras are the true ones, so what is measured is the voxel head and the renderer.
    """

    name = "ground-truth depth and cameras -> voxel head"
    process_res = None  # the views are used at their size
    patch_size = None

    def __init__(self, model, depths: torch.Tensor, device: str = "cpu") -> None:
        self.model = model
        self.depths = depths
        self.device = device

    def predict_cameras(self, images: torch.Tensor):
        return self._cameras

    def predict(self, images: torch.Tensor):
        raise TypeError("the geometry oracle needs the true cameras: it only runs posed (optimize)")

    def prepare(self, cameras) -> GroundTruthDepthBackend:
        self._cameras = cameras
        return self

    def optimize(self, images, cameras, steps, *, progress=True, depth_refine=None, masks=None):
        from voxeltto.head.lift import masked_depth
        from voxeltto.head.normalize import gaussians_to_user, normalize_cameras
        from voxeltto.pipeline import Prediction

        depth = self.depths.to(self.device)  # exact depth: no TTO
        cams_n, u2h = normalize_cameras(cameras, depth)
        if masks is not None:  # the masked-out pixels have no depth: not lifted
            depth = masked_depth(depth, masks)
        conf = torch.full_like(depth, 2.0)  # DA3-style confidence (>= 1): uniform
        with torch.no_grad():
            out = self.model.run_vfm(images.to(self.device))[0]
            feats = [p[0] for p, _ in out.feats]
            h = self.model.head(feats, images, depth * u2h.s, conf, cams_n)
        g = gaussians_to_user(h.decoded.gaussians, u2h).detach()
        return Prediction(g, cameras, depth, conf, voxels=len(h.voxels),
                          gaussian_conf=h.voxels.conf[h.decoded.voxel].detach()), []


def _parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size must look like 112x168, got {text!r}") from None
    if h <= 0 or w <= 0 or h % 14 or w % 14:
        raise InputError(f"--size {text}: both sides must be positive multiples of 14 (the patch size)")
    return h, w


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.3f}" if abs(x) < 100 else f"{x:.1f}"


def run(args: argparse.Namespace) -> int:
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views
    from voxeltto.io.outdir import check_output_dir
    from voxeltto.pipeline import ReconstructOptions

    h, w = _parse_size(args.size)
    progress = not args.quiet
    out = Path(args.out)
    check_output_dir(out)  # before any computation
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if progress:
            print(msg, file=sys.stderr, flush=True)

    say(f"[demo] ray-casting procedural room (seed {args.seed}): 12 frames at {h}x{w} ...")
    scene = make_scene(args.seed, "room")
    views = render_views(scene, make_trajectory(scene, 12, "video", h, w, seed=args.seed))
    test_idx = [1, 4, 7, 10]
    inputs, test = views.select([i for i in range(12) if i not in test_idx]), views.select(test_idx)
    backend, weights, trained = _backend(args, say)
    opts = ReconstructOptions(preset=args.preset, weights=weights, tto_steps=args.tto_steps,
                              renderer=args.renderer, progress=progress)
    runs, folders = _runs(args, backend, opts, inputs, test, say)
    rows, writes = _rows(runs, folders, test)
    table = _table(rows)
    stage_times = {name: rec.summary["timings_s"] for name, (rec, _) in runs.items()}
    summary = {"seed": args.seed, "size": [h, w], "preset": args.preset, "trained_weights": trained,
               "input_views": len(inputs), "test_views": len(test), "rows": rows, "timings_s": stage_times,
               "total_s": round(time.perf_counter() - t0, 2)}
    say(f"[demo] writing {out}/ ...")
    _write(out, writes, summary, table)
    print(f"\nVoxelTTO demo: procedural room seed {args.seed}, {len(inputs)} input + {len(test)} test views "
          f"at {h}x{w}, preset {args.preset}, {'trained' if trained else 'UNTRAINED'} weights, renderer "
          f"{args.renderer}\n")
    print(table)
    print("\ntime per stage (s):")
    for name, t in stage_times.items():
        print(f"  {name}: " + ", ".join(f"{k} {v:.2f}" for k, v in t.items()))
    print(f"\nwrote {out}/ (per run: scene.ply, cameras.json, renders/, depth/, report.html, viewer.html; "
          f"demo_summary.json, demo_table.md) in {summary['total_s']:.1f} s")
    return 0


def _backend(args: argparse.Namespace, say):
    """(backend, weights spec, trained): the preset's bundled weights, else an untrained model."""
    from voxeltto.build import bundled_weights
    from voxeltto.pipeline import load_backend

    weights = args.weights
    trained = weights not in (None, "random") or (weights is None and bundled_weights(args.preset).is_file())
    if not trained:
        weights = "random"
        say(f"[demo] NOTE: no trained weights are bundled for preset {args.preset!r} yet "
            f"(expected {bundled_weights(args.preset)}); the VFM and head are UNTRAINED (seeded). Runs "
            "1-2 then show the pipeline and TTO's pose fit, not reconstruction quality; run 3 feeds the "
            "true depth to the head.")
    return load_backend(args.preset, weights, "cpu"), weights, trained


def _runs(args: argparse.Namespace, backend, opts, inputs, test, say) -> tuple[dict, dict]:
    """Every run of the demo, {name: (reconstruction, its test-view evaluation)}, and the output
    folders of the names that do not make their own."""
    from voxeltto.pipeline import evaluate_views, reconstruct

    unposed_in, posed_in = inputs.select(list(range(len(inputs)))), inputs.select(list(range(len(inputs))))
    unposed_in.meta = {**inputs.meta, "has_cameras": False}
    posed_in.meta = {**inputs.meta, "has_cameras": True}
    # the photometric depth refinement (tto.refine) is part of the posed run when the preset
    # enables it; the demo then also shows the posed run without it, so its share is visible
    refines = bool(backend.model.cfg.tto.depth_refine)
    n_runs = 4 if refines else 3
    runs, folders = {}, {}
    say(f"[demo] run 1/{n_runs}: unposed ...")
    rec = reconstruct(unposed_in, opts, backend=backend)
    runs["unposed"] = (rec, evaluate_views(rec, test, input_cameras=inputs.cameras, renderer=args.renderer))
    say(f"[demo] run 2/{n_runs}: posed, {args.tto_steps} TTO steps ...")
    rec = reconstruct(posed_in, opts, backend=backend)
    runs["posed + TTO"] = (rec, evaluate_views(rec, test, renderer=args.renderer))
    if refines:
        say(f"[demo] run 3/{n_runs}: posed, {args.tto_steps} TTO steps, without the depth refinement ...")
        rec = reconstruct(posed_in, replace(opts, depth_refine=False), backend=backend)
        runs["posed + TTO, no depth refine"] = (rec, evaluate_views(rec, test, renderer=args.renderer))
        folders["posed + TTO, no depth refine"] = "posed_TTO_no_refine"
    say(f"[demo] run {n_runs}/{n_runs}: geometry oracle (true depth + cameras -> voxel head) ...")
    oracle = GroundTruthDepthBackend(backend.model, posed_in.depths).prepare(posed_in.cameras)
    rec = reconstruct(posed_in, opts, backend=oracle)
    runs["geometry oracle"] = (rec, evaluate_views(rec, test, renderer=args.renderer))
    return runs, folders


def _rows(runs: dict, folders: dict, test) -> tuple[list[dict], list[tuple]]:
    """The table's rows, and per run (reconstruction, folder, report extras) to write."""
    rows, writes = [], []
    for name, (rec, (m, renders, _)) in runs.items():
        s = rec.summary
        tto = s.get("tto", {})
        rows.append({
            "run": name,
            "input PSNR": s["metrics"]["input views"].get("PSNR"),
            "input SSIM": s["metrics"]["input views"].get("SSIM"),
            "test PSNR": m.get("PSNR"), "test SSIM": m.get("SSIM"), "test AbsRel": m.get("AbsRel"),
            "rot err before (deg)": tto.get("rot_err_deg", {}).get("before"),
            "rot err after (deg)": tto.get("rot_err_deg", {}).get("after"),
            "gaussians": s["counts"]["gaussians"],
            "time (s)": s["timings_s"]["total"],
        })
        sub = folders.get(name, name.replace(" + ", "_").replace(" ", "_"))
        rec.summary["metrics"]["test views"] = m
        extra = {"title": f"VoxelTTO demo: {name}", "test_gt": test.images, "test_renders": renders,
                 "test_names": list(test.names)}
        writes.append((rec, sub, extra))
    return rows, writes


def _table(rows: list[dict]) -> str:
    cols = list(rows[0])
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(r["run"] if c == "run" else str(r[c]) if c == "gaussians"
                                       else _fmt(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def _write(out: Path, writes: list[tuple], summary: dict, table: str) -> None:
    """Every run's folder, demo_summary.json and demo_table.md: all or nothing (replaces a previous
    demo)."""
    from voxeltto.io.atomic import atomic_write_text
    from voxeltto.io.outdir import staged_output
    from voxeltto.pipeline import write_outputs

    with staged_output(out, command="demo") as stage:
        for rec, sub, extra in writes:
            (stage / sub).mkdir()
            write_outputs(rec, stage / sub, progress=False, report_extra=extra)
        atomic_write_text(stage / "demo_summary.json", json.dumps(summary, indent=2, default=float))
        atomic_write_text(stage / "demo_table.md", table + "\n")
