"""``voxeltto render``: RGB and depth of a reconstructed scene from any cameras, or a fly-through."""

from __future__ import annotations

import argparse
from pathlib import Path

from voxeltto.render import RENDER_MODES

EXAMPLES = """examples:
  # the scene's own cameras (cameras.json written by reconstruct)
  voxeltto render --scene out/ --out out/renders_again
  # any cameras in the scene's frame: transforms.json, COLMAP model, cameras.json
  voxeltto render --scene out/ --cameras test/transforms.json --renderer R --out test_renders/
  # a smooth fly-through video (MP4 with imageio-ffmpeg installed, else GIF)
  voxeltto render --scene out/ --trajectory orbit --frames 90 --out video/
  voxeltto render --scene out/ --trajectory interpolate --fps 30 --out video/
  # any output size: a scene processed at 112 px, rendered at 1080p (intrinsics scaled with it)
  voxeltto render --scene out/ --trajectory orbit --size 1920x1080 --out video_1080p/
  voxeltto render --scene out/ --scale 4 --out renders_4x/

--out must be a new or empty folder, or an earlier render's --out, which is replaced as a whole when
the render finished; a folder holding anything else is refused and left untouched.
"""


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("render", help="render a scene from cameras or along a fly-through",
                       description="Render RGB and depth of a reconstructed scene from any cameras in the "
                                   "scene's frame (the user's frame when reconstruct was given cameras), "
                                   "or a smooth fly-through video.",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", required=True, metavar="DIR", help="a reconstruct --out folder")
    p.add_argument("--cameras", metavar="PATH", help="transforms.json, COLMAP model or cameras.json "
                                                     "(default: the scene's cameras.json)")
    p.add_argument("--renderer", choices=RENDER_MODES, default="V", help="V (default) or R")
    p.add_argument("--trajectory", choices=("orbit", "interpolate"),
                   help="render a fly-through video around / through the cameras instead")
    p.add_argument("--frames", type=int, default=60, help="fly-through frames, 2..100000 (default 60)")
    p.add_argument("--fps", type=int, default=24, help="fly-through frame rate, 1..240 (default 24)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--size", metavar="WxH",
                      help="output size, e.g. 1920x1080 (intrinsics scaled with it; default: the cameras')")
    size.add_argument("--scale", type=float, metavar="F",
                      help="output size as a factor of the cameras' size, e.g. 4 (intrinsics scaled with it)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder: new, empty, or an earlier render's --out (replaced as a whole)")
    return p


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from voxeltto.cli.trajectory import interpolate_trajectory, orbit_trajectory
    from voxeltto.core.errors import InputError
    from voxeltto.data.inputs import load_cameras_file
    from voxeltto.io.media import colorize_depth, save_png, write_video
    from voxeltto.io.outdir import check_output_dir, staged_output
    from voxeltto.pipeline import check_scene_dir, load_scene, render_views, unique_stems

    if not 2 <= args.frames <= 100_000:
        raise InputError(f"--frames must be between 2 and 100000, got {args.frames}")
    if not 1 <= args.fps <= 240:
        raise InputError(f"--fps must be between 1 and 240 frames per second, got {args.fps}")
    out_size = _parse_size(args.size, args.scale)
    check_scene_dir(args.scene)
    inputs = [args.scene, args.cameras]
    check_output_dir(args.out, inputs=inputs)  # before rendering anything
    g, scene_cams, scene_names = load_scene(args.scene)
    if args.cameras:
        cams, names = load_cameras_file(args.cameras)
    elif scene_cams is not None:
        cams, names = scene_cams, scene_names
    else:
        raise InputError(f"{args.scene}: no cameras.json in the scene; pass --cameras FILE")
    if args.trajectory:
        traj = orbit_trajectory(cams, args.frames) if args.trajectory == "orbit" else \
            interpolate_trajectory(cams, args.frames)
        traj = _sized(traj, out_size)
        rgb, _, _ = render_views(g, traj, args.renderer, progress=not args.quiet)
        with staged_output(args.out, inputs=inputs, command="render") as stage:
            path = write_video(stage / f"{args.trajectory}.mp4", rgb, fps=args.fps)
        print(f"wrote {Path(args.out) / path.name} ({len(traj)} frames, {traj.height}x{traj.width})")
        return 0
    cams = _sized(cams, out_size)
    rgb, depth, _ = render_views(g, cams, args.renderer, progress=not args.quiet)
    with staged_output(args.out, inputs=inputs, command="render") as stage:
        for i, s in enumerate(unique_stems(names)):
            save_png(stage / f"{s}.png", rgb[i])
            np.save(stage / f"{s}_depth.npy", depth[i].numpy().astype(np.float32))
            save_png(stage / f"{s}_depth.png", colorize_depth(depth[i]))
    print(f"wrote {len(names)} renders at {cams.width}x{cams.height} (RGB .png, depth .npy/.png) to "
          f"{args.out}")
    return 0


MAX_SIDE = 8192


def _parse_size(size: str | None, scale: float | None) -> tuple[str, float | tuple[int, int]] | None:
    """``--size WxH`` or ``--scale F`` as ("size", (h, w)) / ("scale", f); None for neither."""
    from voxeltto.core.errors import InputError

    if size is not None:
        try:
            w, h = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise InputError(f"--size must look like 1920x1080 (width x height), got {size!r}") from None
        if not (16 <= w <= MAX_SIDE and 16 <= h <= MAX_SIDE):
            raise InputError(f"--size sides must be 16..{MAX_SIDE} px, got {size}")
        return "size", (h, w)
    if scale is not None:
        if not 0 < scale <= 16:
            raise InputError(f"--scale must be in (0, 16], got {scale:g}")
        return "scale", scale
    return None


def _sized(cams, out_size):
    """``cams`` imaged at the requested size: the same views, the intrinsics scaled per axis."""
    from voxeltto.core.errors import InputError

    if out_size is None:
        return cams
    kind, v = out_size
    h, w = v if kind == "size" else (round(cams.height * v), round(cams.width * v))
    if not (16 <= w <= MAX_SIDE and 16 <= h <= MAX_SIDE):
        raise InputError(f"--scale {v:g} gives {w}x{h} px; the sides must be 16..{MAX_SIDE}")
    return cams.resize(h, w)
