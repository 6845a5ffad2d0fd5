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

def add_parser(sub) -> argparse.ArgumentParser:
    from voxeltto.io.exports import EXPORT_FORMATS

    p = sub.add_parser("export", help="export a scene as PLY, .splat, COLMAP or GLB points",
                       description="Export a reconstructed scene: " + ", ".join(
                           f"{k} ({f.description})" for k, f in EXPORT_FORMATS.items()) + ".",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", required=True, metavar="DIR", help="a reconstruct --out folder")
    p.add_argument("--format", required=True, choices=tuple(EXPORT_FORMATS))
    p.add_argument("--out", metavar="PATH",
                   help="output file (folder for colmap), never an existing file voxeltto did not write; "
                        "default inside --scene")
    return p


def run(args: argparse.Namespace) -> int:
    from voxeltto.io.exports import EXPORT_FORMATS
    from voxeltto.io.outdir import (
        check_output_dir,
        check_output_file,
        register_output,
        staged_output,
        write_failed,
    )
    from voxeltto.pipeline import check_scene_dir, load_scene

    fmt = EXPORT_FORMATS[args.format]
    scene = check_scene_dir(args.scene)
    out = Path(args.out) if args.out else scene / fmt.default_name
    inputs = [scene / "scene.ply", scene / "cameras.json"]
    if fmt.suffix is None:
        check_output_dir(out, inputs=[scene])  # before reading the scene
    else:
        check_output_file(out, inputs=inputs, suffixes=(fmt.suffix,))
    g, cams, names = load_scene(scene)
    if fmt.suffix is None:
        with staged_output(out, inputs=[scene], command="export") as stage:
            fmt.write(stage, g, cams, names)
    else:
        existed = out.exists()
        try:
            fmt.write(out, g, cams, names)
        except OSError as e:
            raise write_failed(out, e, kept=f"the previous {out.name} is unchanged" if existed
                               else f"nothing was written to {out}") from e
    try:
        register_output(out)  # inside the scene folder: part of that output
    except OSError as e:
        raise write_failed(out.parent, e, kept=f"{out} was written") from e
    print(f"wrote {out}")
    return 0
