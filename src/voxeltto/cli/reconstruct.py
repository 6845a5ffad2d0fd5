"""``voxeltto reconstruct``: photos (with or without cameras) -> a 3DGS scene and its by-products."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from voxeltto.pipeline.options import ReconstructOptions

from .flags import Flag, add_option_flags, options_from_args

EXAMPLES = """examples:
  # unposed photos: cameras are predicted
  voxeltto reconstruct --images photos/ --out out/
  # posed: nerfstudio transforms.json, a COLMAP model folder, or our cameras.json (runs TTO)
  voxeltto reconstruct --images photos/ --cameras photos/transforms.json --out out/
  voxeltto reconstruct --images photos/ --cameras colmap/sparse/0 --tto-steps 50 --out out/
  # the paper's route: its TTO losses and LoRA placement, lift with the adapted predicted cameras
  voxeltto reconstruct --images photos/ --cameras photos/transforms.json --route paper --out out/
  # no TTO: the cameras go into the VFM's camera encoder (the paper's "Camera Enc." row)
  voxeltto reconstruct --images photos/ --cameras photos/transforms.json --route camera_enc --out out/
  # explicit files, trained weights of another preset, the 3DGS rasterizer, GPU
  voxeltto reconstruct --images a.jpg b.jpg c.jpg --preset da3-small --weights runs/small/model.safetensors \\
      --renderer R --device cuda --out out/
  # plumbing check without any weights (an untrained model: the outputs are meaningless)
  voxeltto reconstruct --images photos/ --weights random --out smoke_out
  # a video: the sharpest frame of every half second (long videos run in windows by themselves)
  voxeltto reconstruct --video clip.mp4 --fps 2 --out out/

writes into --out: scene.ply (3DGS PLY), cameras.json, colmap/ (COLMAP text model), depth/ and
conf/ (.npy + colourised .png per view), renders/ (input views re-rendered), summary.json
(timings_s per stage, counts, TTO losses and pose errors before/after when cameras were given)
and report.html (self-contained).

--out must be a new or empty folder, or the --out folder of an earlier run, which is then replaced
as a whole. A folder holding anything else (your photos, a COLMAP model, other files) is refused
and left untouched, as is any input path; this is checked before any computation. The outputs are
built in a hidden folder beside --out and swapped in by one rename only when the whole run
succeeded: a failed or interrupted run leaves the previous outputs as they were.
"""


# how ReconstructOptions' fields are spelled here (every other field: --its-name, its docstring)
RECONSTRUCT_FLAGS = {
    "weights": Flag(metavar="PATH_OR_HUB_ID"),
    "preset": Flag(note="(see `voxeltto info --preset ...`)"),
    "max_views": Flag(metavar="N"),
    "depth_refine": Flag(words={"auto": None, "on": True, "off": False}),
    "window": Flag(metavar="K"),
    "overlap": Flag(metavar="O"),
    "holdout": Flag(metavar="K"),
    "refine": Flag(metavar="STEPS"),
    "refine_config": Flag(metavar="FILE"),
    "progress": Flag(name="quiet", help="no progress output"),
}


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("reconstruct", help="photos (+ optional cameras) -> 3DGS scene",
                       description="Reconstruct a 3D Gaussian Splatting scene from photos. With --cameras "
                                   "the given cameras supervise a short test-time optimization (TTO) and "
                                   "all outputs are in the cameras' frame and units.",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", nargs="+", metavar="DIR_OR_FILES",
                     help="a folder of images or the image files")
    src.add_argument("--video", metavar="FILE",
                     help="a video (any container FFmpeg reads; needs the video extra): the sharpest frame "
                          "of each interval of --fps or --frames")
    pick = p.add_mutually_exclusive_group()
    pick.add_argument("--fps", type=float, metavar="F", help="with --video: frames kept per second of video")
    pick.add_argument("--frames", type=int, metavar="N",
                      help="with --video: N frames spread over the whole video (default 32)")
    p.add_argument("--masks", metavar="DIR",
                   help="one PNG per image (the image's name with .png; white keeps a pixel): the masked "
                        "pixels are not lifted, do not vote in the depth-scale fit nor count in the metrics")
    p.add_argument("--mask-color", metavar="R,G,B",
                   help="drop the pixels of this constant background colour (0..255 each, within 8)")
    p.add_argument("--cameras", metavar="PATH",
                   help="transforms.json (nerfstudio), a COLMAP model folder, or cameras.json")
    add_option_flags(p, ReconstructOptions, RECONSTRUCT_FLAGS)
    p.add_argument("--skip-unmatched", action="store_true",
                   help="ignore images without a camera (and cameras without an image) instead of failing")
    p.add_argument("--no-report", action="store_true", help="do not write report.html")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder: new, empty, or an earlier run's --out (replaced as a whole); "
                        "never a folder with other files")
    return p


def load_views(images: list[str], cameras: str | None, *, skip_unmatched: bool = False):
    """The CLI's input checks on top of :func:`voxeltto.data.inputs.load_input`."""
    from voxeltto.core.errors import InputError
    from voxeltto.data.inputs import load_input

    if len(images) == 1 and Path(images[0]).is_dir():
        d = Path(images[0])
        entries = [p for p in d.iterdir() if not p.name.startswith(".")]
        if not entries:
            raise InputError(f"{d}: the folder is empty; put the photos (.png, .jpg, ...) there or pass the "
                           "files with --images a.jpg b.jpg ...")
    for f in images:
        if not Path(f).exists():
            raise InputError(f"{f}: no such file or folder (check the --images path)")
    src = images[0] if len(images) == 1 else list(images)
    if cameras is not None and not Path(cameras).exists():
        raise InputError(f"{cameras}: cameras file or folder does not exist (check the --cameras path)")
    return load_input(src, cameras, skip_unmatched=skip_unmatched)


def run(args: argparse.Namespace) -> int:
    from voxeltto.build import check_preset, check_weights
    from voxeltto.core.distributed import env_world_size, init_distributed, shutdown_distributed
    from voxeltto.core.errors import InputError
    from voxeltto.io.outdir import check_output_dir
    from voxeltto.pipeline import reconstruct, write_reconstruction

    opt = options_from_args(ReconstructOptions, args, RECONSTRUCT_FLAGS).validate()
    if args.video is None and (args.fps is not None or args.frames is not None):
        raise InputError("--fps and --frames choose frames of a --video; with --images, pass --max-views")
    if args.video is not None and args.cameras is not None:
        raise InputError("--cameras cannot be matched to the frames of a --video; pass the frames as "
                         "--images")
    inputs = [*(args.images or [args.video]), args.cameras, args.masks, args.refine_config,
              None if args.weights in (None, "random") else args.weights]
    check_output_dir(args.out, inputs=inputs)  # before any computation: hours may follow
    check_preset(opt.preset)  # before reading any image: fail fast on a typo
    check_weights(opt.weights, opt.preset)
    views = _input_views(args)
    dist = None
    if env_world_size() > 1:  # under torchrun: the windows are spread over the ranks, rank 0 writes
        dist = init_distributed("cuda" if opt.device.startswith("cuda") else "cpu")
        opt = dataclasses.replace(opt, device=str(dist.device))
    try:
        rec = reconstruct(views, opt, dist=dist)
        if rec is None:  # not rank 0
            return 0
        if args.images:  # where `voxeltto refine` finds them again
            rec.summary["inputs"] = _recorded_inputs(args)
        files = write_reconstruction(rec, args.out, report=not args.no_report, progress=args.progress,
                                     inputs=inputs)
    finally:
        if dist is not None:
            shutdown_distributed(dist)
    print("\n".join(summary_lines(rec.summary, files)), file=sys.stdout)
    return 0


def _input_views(args: argparse.Namespace):
    """The views of ``--images`` / ``--cameras`` or of ``--video``, masked by ``--masks`` /
    ``--mask-color``."""
    if args.video is not None:
        from voxeltto.data.video import load_video_views

        frames = args.frames if args.frames is not None else (None if args.fps is not None else 32)
        views = load_video_views(args.video, fps=args.fps, frames=frames)
        v = views.meta["video"]
        if args.progress:
            print(f"{args.video}: {len(views)} frames of {v['duration_s'] or 0:.1f} s ({v['selection']})",
                  file=sys.stderr)
    else:
        views = load_views(args.images, args.cameras, skip_unmatched=args.skip_unmatched)
    if args.masks is not None or args.mask_color is not None:
        from voxeltto.data.inputs import apply_masks

        views = apply_masks(views, args.masks, _mask_color(args.mask_color))
        if args.progress:
            f = views.meta["masked_fraction"]
            print(f"masks: {100 * sum(f) / len(f):.1f} % of the pixels left out (per view "
                  f"{100 * min(f):.1f}-{100 * max(f):.1f} %)", file=sys.stderr)
    return views


def _recorded_inputs(args: argparse.Namespace) -> dict:
    """summary.json's ``inputs``: the input paths, absolute."""
    def absolute(p: str | None) -> str | None:
        return None if p is None else str(Path(p).resolve())

    return {"images": [absolute(f) for f in args.images], "cameras": absolute(args.cameras),
            "masks": absolute(args.masks), "mask_color": _mask_color(args.mask_color)}


def summary_lines(s: dict, files: dict) -> list[str]:
    """What ``reconstruct`` prints at the end: counts, TTO, refinement, the metrics, the files."""
    c = s["counts"]
    lines = [f"reconstructed {c['views']} views -> {c['gaussians']} Gaussians from {c['voxels']} voxels "
             f"in {s['timings_s'].get('total', 0):.1f} s ({s['frame']} frame)"]
    if "tto" in s:
        t = s["tto"]
        route = "" if s["route"] == "default" else f" ({s['route']} route)"
        lines.append(f"TTO {t['steps']} steps{route}: rotation error {t['rot_err_deg']['before']:.3f} -> "
                     f"{t['rot_err_deg']['after']:.3f} deg, translation error "
                     f"{t['trans_err']['before']:.4f} -> {t['trans_err']['after']:.4f}")
    if "camera_enc" in s:
        c = s["camera_enc"]
        lines.append(f"camera_enc route (no TTO): the VFM's cameras under the given ones: rotation error "
                     f"{c['rot_err_deg']:.3f} deg, translation error {c['trans_err']:.4f}")
    if "refine" in s:
        r = s["refine"]
        lines.append(f"refined {r['steps']} steps ({r['config']['render_mode']}) in {r['seconds']:.1f} s"
                     + (" (interrupted; --keep-partial)" if r["interrupted"] else "")
                     + f": input-view PSNR {s['metrics']['input views before refine']['PSNR']:.3f} -> "
                       f"{s['metrics']['input views']['PSNR']:.3f}")
    m = s["metrics"]["input views"]
    lines.append("input-view re-render: " + ", ".join(f"{k} {v:.3f}" for k, v in m.items()))
    if "test views" in s["metrics"]:
        lines.append(f"held-out views ({len(s.get('holdout', []))}): "
                     + ", ".join(f"{k} {v:.3f}" for k, v in s["metrics"]["test views"].items()))
    lines.append(f"wrote {files['scene']} (and cameras.json, colmap/, depth/, conf/, renders/, summary.json"
                 + (", report.html)" if "report" in files else ")"))
    return lines


def _mask_color(text: str | None) -> tuple[float, float, float] | None:
    from voxeltto.core.errors import InputError

    if text is None:
        return None
    try:
        rgb = tuple(int(v) for v in text.split(","))
    except ValueError:
        rgb = ()
    if len(rgb) != 3 or not all(0 <= v <= 255 for v in rgb):
        raise InputError(f"--mask-color must be R,G,B with each 0..255, got {text!r}")
    return tuple(v / 255 for v in rgb)
