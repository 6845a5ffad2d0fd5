"""``voxeltto demo``: the embedded-default end-to-end run.

Until the trained demo weights land (see the demo issue) this runs the longest pipeline that
exists and says so.
"""

from __future__ import annotations

import argparse
import math

import torch


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="run the built-in end-to-end demo",
                       description="Run the built-in end-to-end demo on a procedural scene.")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--seed", type=int, default=0)
    return p


def run(args: argparse.Namespace) -> int:
    from voxeltto.core import Cameras, intrinsics_matrix, make_w2c, quat_to_rotmat, umeyama

    g = torch.Generator().manual_seed(args.seed)
    n = 8
    ang = torch.linspace(0, 2 * math.pi, n + 1)[:-1]
    centres = torch.stack([3 * torch.cos(ang), torch.zeros(n), 3 * torch.sin(ang)], -1)
    q = torch.randn(n, 4, generator=g)
    w2c = make_w2c(quat_to_rotmat(q), -(quat_to_rotmat(q) @ centres[..., None])[..., 0])
    K = intrinsics_matrix(torch.full((n,), 200.0), torch.full((n,), 200.0), torch.full((n,), 112.0),
                          torch.full((n,), 112.0))
    cams = Cameras(w2c, K, 224, 224)
    sim = umeyama(cams.centers, 2.0 * cams.centers + 1.0)
    print("VoxelTTO demo (foundation stage): the networks, renderer and data generator are not in this")
    print("build yet, so the demo only exercises the shared camera/geometry layer:")
    print(f"  built {len(cams)} orbit cameras at {cams.height}x{cams.width}; mean centre distance "
          f"{cams.centers.norm(dim=-1).mean():.3f}")
    print(f"  Umeyama recovered scale {float(sim.s):.6f} (expected 2.0)")
    return 0
