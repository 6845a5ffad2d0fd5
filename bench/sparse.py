"""Submanifold k3 conv of the pure-PyTorch sparse backend: rulebook vs gather table, side by side.

    .venv/bin/python bench/sparse.py --threads 1

Voxels are a one-voxel-thick sphere shell (a surface, like the head's lifted depth) of radius r
voxels, rows in random order; for every (r, C) both implementations run on the same tensor with
the same C -> C weights (best of ``--repeat`` after one warm-up; rulebooks are built outside the
timed call, as the U-Net builds each level's once). ``fwd+bwd`` also backpropagates a sum into
the features and the weight. It prints the share of the 27 taps that hold a voxel.
"""

from __future__ import annotations

import argparse

import torch

from _common import median_time
from voxeltto.head.sparse import SparseTensor
from voxeltto.head.sparse import torch_backend as tb


def shell(radius: float, seed: int = 0) -> torch.Tensor:
    """(V, 3) unique voxels of a sphere shell of ``radius`` voxels, shuffled."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(int(40 * radius * radius), 3, generator=g)
    c = torch.unique(torch.floor(d / d.norm(dim=1, keepdim=True) * radius).long(), dim=0)
    return c[torch.randperm(len(c), generator=g)]


def best(fn, repeat: int) -> float:
    return median_time(fn, repeat, reduce=min)


def _call(x: SparseTensor, w: torch.Tensor, impl: str, backward: bool):
    def fn() -> None:
        if not backward:
            with torch.no_grad():
                tb.subm_conv3d(x, w, None, impl=impl)
            return
        f, wi = x.feats.clone().requires_grad_(), w.clone().requires_grad_()
        tb.subm_conv3d(x.replace(f), wi, None, impl=impl).feats.sum().backward()
    return fn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["20:16", "40:64", "130:64", "65:128", "30:256"],
                    help="radius:channels pairs")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"threads {torch.get_num_threads()}, torch {torch.__version__}")
    print("| voxels | C | taps present | pass | gather s | rulebook s | gather / rulebook |")
    print("|---|---|---|---|---|---|---|")
    for spec in args.sizes:
        r, ch = spec.split(":")
        c = shell(float(r))
        x = SparseTensor.from_coords(torch.randn(len(c), int(ch)), c, backend="torch")
        w = torch.randn(int(ch), 3, 3, 3, int(ch)) * 0.05
        present = float((tb._neighbour_table(x, 3) < len(c)).float().mean())
        tb._rulebook(x, 3)
        for mode in ("fwd", "fwd+bwd"):
            t = {impl: best(_call(x, w, impl, mode == "fwd+bwd"), args.repeat) for impl in tb.SUBM_IMPLS}
            print(f"| {len(c)} | {ch} | {present:.0%} | {mode} | {t['gather']:.3f} | {t['rulebook']:.3f} | "
                  f"{t['gather'] / t['rulebook']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
