"""``voxeltto export``: a reconstructed scene in the formats other tools read."""

from __future__ import annotations

import argparse
from pathlib import Path

EXAMPLES = """examples:
  voxeltto export --scene out/ --format splat            # out/scene.splat (web splat viewers)
  voxeltto export --scene out/ --format glb-points --out points.glb
  voxeltto export --scene out/ --format colmap --out colmap_model/   # text model of the cameras
  voxeltto export --scene out/ --format ply --out copy.ply

An existing file is never overwritten unless voxeltto wrote it (the default outputs inside --scene
are replaced); a --out colmap folder must be new, empty or an earlier export (replaced as a whole).
"""

_DEFAULT = {"ply": "scene_export.ply", "splat": "scene.splat", "glb-points": "scene_points.glb",
            "colmap": "colmap_export"}


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("export", help="export a scene as PLY, .splat, COLMAP or GLB points",
                       description="Export a reconstructed scene: ply (3DGS PLY), splat (the web viewers' "
                                   "32-byte format), colmap (text model of the cameras, points from the "
                                   "Gaussian means), glb-points (coloured point cloud).",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", required=True, metavar="DIR", help="a reconstruct --out folder")
    p.add_argument("--format", required=True, choices=("ply", "splat", "colmap", "glb-points"))
    p.add_argument("--out", metavar="PATH",
                   help="output file (folder for colmap), never an existing file voxeltto did not write; "
                        "default inside --scene")
    return p


_SUFFIX = {"ply": ".ply", "splat": ".splat", "glb-points": ".glb"}


def run(args: argparse.Namespace) -> int:
    from voxeltto.cli.scene_io import check_scene_dir, load_scene, write_ply
    from voxeltto.core.errors import InputError
    from voxeltto.io.outdir import check_output_dir, check_output_file, register_output, staged_output

    scene = check_scene_dir(args.scene)
    out = Path(args.out) if args.out else scene / _DEFAULT[args.format]
    inputs = [scene / "scene.ply", scene / "cameras.json"]
    if args.format == "colmap":
        check_output_dir(out, inputs=[scene])  # before reading the scene
    else:
        check_output_file(out, inputs=inputs, suffixes=(_SUFFIX[args.format],))
    g, cams, names = load_scene(scene)
    if args.format == "ply":
        write_ply(out, g)
    elif args.format == "splat":
        from voxeltto.io.splat import write_splat

        write_splat(out, g)
    elif args.format == "glb-points":
        from voxeltto.io.glb import write_glb_gaussians

        write_glb_gaussians(out, g, min_opacity=1.0 / 255.0)
    else:
        if cams is None:
            raise InputError(f"{scene}: no cameras.json, nothing to export as COLMAP")
        import torch

        from voxeltto.core.sh import sh_to_rgb
        from voxeltto.io import colmap as colmap_io

        keep = g.opacities > 0.5
        pts = colmap_io.ColmapPoints.empty()
        if bool(keep.any()):
            m = g.means[keep].double().numpy()
            rgb = (sh_to_rgb(g.sh[keep, 0]).clamp(0, 1) * 255).round().to(torch.uint8).numpy()
            pts = _points(colmap_io, m, rgb)
        model = colmap_io.cameras_to_model(cams.to(dtype=torch.float64), names, points=pts)
        with staged_output(out, inputs=[scene]) as stage:
            colmap_io.write_model(model, stage, binary=False)
    register_output(out)  # inside the scene folder: it stays a folder of ours
    print(f"wrote {out}")
    return 0


def _points(colmap_io, xyz, rgb):
    """ColmapPoints of the opaque Gaussian means, with empty tracks."""
    import numpy as np

    n = len(xyz)
    return colmap_io.ColmapPoints(np.arange(1, n + 1, dtype=np.int64), xyz, rgb, np.zeros(n),
                                  [np.zeros((0, 2), np.int64) for _ in range(n)])
