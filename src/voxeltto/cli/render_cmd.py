"""``voxeltto render``: RGB and depth of a reconstructed scene from any cameras, or a fly-through."""

from __future__ import annotations

import argparse
from pathlib import Path

EXAMPLES = """examples:
  # the scene's own cameras (cameras.json written by reconstruct)
  voxeltto render --scene out/ --out out/renders_again
  # any cameras in the scene's frame: transforms.json, COLMAP model, cameras.json
  voxeltto render --scene out/ --cameras test/transforms.json --renderer R --out test_renders/
  # a smooth fly-through video (MP4 with imageio-ffmpeg installed, else GIF)
  voxeltto render --scene out/ --trajectory orbit --frames 90 --out video/
  voxeltto render --scene out/ --trajectory interpolate --fps 30 --out video/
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
    p.add_argument("--renderer", choices=("V", "R"), default="V", help="V (default) or R")
    p.add_argument("--trajectory", choices=("orbit", "interpolate"),
                   help="render a fly-through video around / through the cameras instead")
    p.add_argument("--frames", type=int, default=60, help="fly-through frames (default 60)")
    p.add_argument("--fps", type=int, default=24, help="fly-through frame rate (default 24)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    return p


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from voxeltto.cli.media import colorize_depth, save_png, write_video
    from voxeltto.cli.scene_io import load_cameras_file, load_scene
    from voxeltto.cli.trajectory import interpolate_trajectory, orbit_trajectory
    from voxeltto.core.errors import InputError
    from voxeltto.pipeline import render_views, view_stem

    g, scene_cams, scene_names = load_scene(args.scene)
    if args.cameras:
        cams, names = load_cameras_file(args.cameras)
    elif scene_cams is not None:
        cams, names = scene_cams, scene_names
    else:
        raise InputError(f"{args.scene}: no cameras.json in the scene; pass --cameras FILE")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.trajectory:
        if args.frames < 2:
            raise InputError("--frames must be at least 2")
        traj = orbit_trajectory(cams, args.frames) if args.trajectory == "orbit" else \
            interpolate_trajectory(cams, args.frames)
        rgb, _, _ = render_views(g, traj, args.renderer, progress=not args.quiet)
        path = write_video(out / f"{args.trajectory}.mp4", rgb, fps=args.fps)
        print(f"wrote {path} ({len(traj)} frames, {traj.height}x{traj.width})")
        return 0
    rgb, depth, _ = render_views(g, cams, args.renderer, progress=not args.quiet)
    for i, n in enumerate(names):
        s = view_stem(n)
        save_png(out / f"{s}.png", rgb[i])
        np.save(out / f"{s}_depth.npy", depth[i].numpy().astype(np.float32))
        save_png(out / f"{s}_depth.png", colorize_depth(depth[i]))
    print(f"wrote {len(names)} renders (RGB .png, depth .npy/.png) to {out}")
    return 0
