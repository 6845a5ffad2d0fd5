"""``voxeltto export``: a reconstructed scene in the formats other tools read."""

from __future__ import annotations

import argparse
from pathlib import Path

from voxeltto.core.errors import InputError

EXAMPLES = """examples:
  voxeltto export --scene out/ --format splat            # out/scene.splat (web splat viewers)
  voxeltto export --scene out/ --format glb-points --out points.glb
  voxeltto export --scene out/ --format colmap --out colmap_model/   # text model of the cameras
  voxeltto export --scene out/ --format ply --out copy.ply
  # what goes into the file: a box, an opacity cut, the most confident voxels, a budget
  voxeltto export --scene out/ --format splat --crop -1,-1,0,1,1,3 --min-opacity 0.05 \
      --conf-percentile 20 --max-gaussians 500000 --out web.splat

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
    f = p.add_argument_group("filters (any format; applied in this order, the counts printed)")
    f.add_argument("--crop", metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="keep the Gaussians whose centre lies in this box (the scene's frame)")
    f.add_argument("--min-opacity", type=float, metavar="A", help="keep opacity >= A (0..1)")
    f.add_argument("--conf-percentile", type=float, metavar="P",
                   help="drop the voxels below the P-th percentile of the scene's confidence (0..100)")
    f.add_argument("--max-gaussians", type=int, metavar="N",
                   help="keep the N largest by opacity x volume")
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
    filt = _filter(args)  # before reading the scene: a bad value is a one-line error
    g, cams, names = load_scene(scene)
    if filt.active:
        from voxeltto.io.ply import read_confidence

        g, counts = filt.apply(g, read_confidence(scene / "scene.ply") if filt.conf_percentile is not None
                               else None)
        steps = ", ".join(f"{name.replace('_', '-')} {n:,}" for name, n in counts[1:])
        print(f"Gaussians: {counts[0][1]:,} in the scene; after {steps}")
        if len(g) == 0:
            raise InputError("the filters keep no Gaussian; loosen them", param=counts[-1][0])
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


def _filter(args: argparse.Namespace):
    from voxeltto.io.exports import ExportFilter

    crop = None
    if args.crop is not None:
        try:
            crop = tuple(float(v) for v in args.crop.split(","))
        except ValueError:
            raise InputError(f"--crop must be six numbers x0,y0,z0,x1,y1,z1, got {args.crop!r}") from None
    return ExportFilter(min_opacity=args.min_opacity, conf_percentile=args.conf_percentile,
                        max_gaussians=args.max_gaussians, crop=crop)
