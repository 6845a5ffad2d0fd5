"""``voxeltto refine``: a finished ``reconstruct`` output in, its scene optimised against its input
views, a new output folder out."""

from __future__ import annotations

import argparse
import sys

from voxeltto.refine import RefineConfig

from .flags import Flag, add_option_flags, given_options

EXAMPLES = """examples:
  # 300 steps of 3DGS's recipe on the scene of out/ (its images found through out/summary.json)
  voxeltto refine --scene out/ --steps 300 --out out_refined/
  # the 3DGS rasterizer, a depth term holding the feed-forward geometry, images given again
  voxeltto refine --scene out/ --images photos/ --render-mode R --config refine.yaml --out out_refined/

The refinement fits the scene to the input images at the size they were given (the model ran at a
smaller one). With cameras (reconstruct --cameras) they stay fixed; an unposed scene refines its
cameras too (a pose and focal correction per view). When reconstruct held views out (--holdout),
their PSNR is logged every 50 steps. --config: a YAML file of voxeltto.refine.RefineConfig fields.

--scene is only read. --out must be a new or empty folder, or an earlier output of voxeltto (replaced
as a whole); it is written in full or not at all. Ctrl-C leaves nothing, unless --keep-partial: then
the scene refined so far is written.
"""


# how RefineConfig's fields are spelled here (every other field: --its-name, its docstring)
REFINE_FLAGS = {"pose_opt": Flag(words={"auto": None, "on": True, "off": False})}


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("refine", help="optimise a reconstructed scene against its input views",
                       description="Refine a reconstructed scene: optimise its Gaussians (and, without "
                                   "given cameras, its cameras) against its input views with 3DGS's recipe.",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", required=True, metavar="DIR", help="a reconstruct --out folder (read only)")
    p.add_argument("--images", nargs="+", metavar="DIR_OR_FILES",
                   help="the scene's input images (default: the paths its summary.json records)")
    p.add_argument("--config", metavar="FILE",
                   help="YAML of voxeltto.refine.RefineConfig fields; the flags below override it")
    p.add_argument("--keep-partial", action="store_true", help="on Ctrl-C write the scene refined so far")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda[:N]")
    p.add_argument("--no-report", action="store_true", help="do not write report.html")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder: new, empty, or an earlier output")
    add_option_flags(p.add_argument_group("the refinement (voxeltto.refine.RefineConfig)"), RefineConfig,
                     REFINE_FLAGS, over="--config")
    return p


def run(args: argparse.Namespace) -> int:
    from voxeltto.cli.reconstruct import load_views
    from voxeltto.core.errors import InputError
    from voxeltto.data.inputs import apply_masks
    from voxeltto.io.outdir import check_output_dir
    from voxeltto.pipeline import check_device, check_scene_dir, write_reconstruction
    from voxeltto.pipeline.refinement import load_reconstruction, read_summary, refine_reconstruction
    check_device(args.device)
    scene = check_scene_dir(args.scene)
    cfg = (RefineConfig() if args.config is None else RefineConfig.load(args.config))
    cfg = cfg.replace(**given_options(RefineConfig, args, REFINE_FLAGS)).validate()
    if cfg.steps < 1:
        raise InputError(f"--steps must be >= 1, got {cfg.steps}", param="steps")
    summary = read_summary(scene)
    rec_in = summary.get("inputs") or {}
    images = args.images or rec_in.get("images")
    if not images:
        raise InputError(f"{scene}/summary.json does not record the input images; pass them with --images")
    cameras = rec_in.get("cameras")
    inputs = [scene, *images, cameras, args.config]
    check_output_dir(args.out, inputs=inputs)  # before any computation

    views = load_views(list(images), cameras, skip_unmatched=True)
    if rec_in.get("masks") or rec_in.get("mask_color"):
        views = apply_masks(views, rec_in.get("masks"),
                            rec_in.get("mask_color") and tuple(rec_in["mask_color"]))
    by_name = {n: i for i, n in enumerate(views.names)}
    names = list(summary.get("views", []))
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InputError(f"the images {images} hold no {missing[:3]} (views of {scene}); pass them with "
                         "--images")
    full = views.select([by_name[n] for n in names])
    held = [n for n in summary.get("holdout", []) if n in by_name]
    test = views.select([by_name[n] for n in held]) if held and summary.get("posed") else None
    if not summary.get("posed"):
        full.meta["has_cameras"] = False
    rec = load_reconstruction(scene, full, summary)
    rec = refine_reconstruction(rec, full, cfg, test=test, keep_partial=args.keep_partial,
                                progress=not args.quiet, device=args.device)
    rec.summary["refined_from"] = str(scene.resolve())
    files = write_reconstruction(rec, args.out, report=not args.no_report, progress=not args.quiet,
                                 inputs=inputs)
    r = rec.summary["refine"]
    m = rec.summary["metrics"]
    line = (f"refined {r['steps']} steps in {r['seconds']:.1f} s"
            + (" (interrupted; --keep-partial)" if r["interrupted"] else "")
            + f": {len(rec.gaussians)} Gaussians; input-view PSNR "
              f"{m['input views before refine']['PSNR']:.2f} -> "
              f"{m['input views']['PSNR']:.2f} dB")
    if "test views" in m:
        line += f"; held-out PSNR {m['test views']['PSNR']:.2f} dB"
    print(line, file=sys.stdout)
    print(f"wrote {files['scene']} (and cameras.json, colmap/, depth/, conf/, renders/, summary.json"
          + (", report.html)" if "report" in files else ")"), file=sys.stdout)
    return 0
