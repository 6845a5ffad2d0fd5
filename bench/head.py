"""Stage timing of the voxel head beside the frozen VFM forward.

    .venv/bin/python bench/head.py                                  # CUDA: the full grid
    .venv/bin/python bench/head.py --presets da3-small --views 2    # a CPU-sized subset
    .venv/bin/python bench/head.py --presets da3-base --views 32 --head-only   # head stages only

For every (preset, views) it times, in one process and one run (median of ``--repeat`` after
``--warmup`` runs; peak memory of the last): the VFM forward (camera-conditioned), the feature
DPT, lift + voxelize, the sparse U-Net and the decoder, and reports the head's share of the
total and its ratio to the VFM, voxel and Gaussian counts, and the peak memory of each stage
(CUDA: allocator peak; CPU: resident-set peak above the stage's start, sampled every 2 ms).

Weights are random, so the VFM's depth is meaningless; to get realistic voxel counts the head
lifts a ray-cast depth instead: a sphere of radius 0.4 R seen by cameras on a circular orbit of
radius R, 60 degree field of view, in the TTO frame (unit mean camera distance), voxel 0.002.
The VFM still runs on the same images so its cost is real.

``--compare`` also times, on the same inputs in the same run, the previous implementations the
current ones replaced: the feature DPT with its output branch at full resolution
(:class:`LegacyFeatureDPT`, a 3x3 conv on [features, RGB branch] at H x W; same trunk weights)
against the current one, and the U-Net with the gather-table submanifold conv
(``use_subm_impl("gather")``) against the rulebook one (same weights, same voxels).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import torch
import torch.nn.functional as F
from torch import nn

from _common import PeakMem
from voxeltto.core.cameras import Cameras, intrinsics_matrix
from voxeltto.core.geometry import make_w2c
from voxeltto.head.config import FeatureDPTConfig
from voxeltto.head.feature_dpt import FeatureDPT
from voxeltto.head.normalize import normalize_cameras
from voxeltto.head.sparse.torch_backend import use_subm_impl
from voxeltto.model import VoxelTTO, VoxelTTOConfig
from voxeltto.vfm.dpt_blocks import interpolate
from voxeltto.vfm.preprocess import imagenet_normalize, normalize_extrinsics


class LegacyFeatureDPT(FeatureDPT):
    """The feature DPT before its output branch moved to the fusion resolution (for --compare):
    fusion output upsampled to H x W, UV embedding, then Conv3x3(f + c_img -> f), ReLU,
    Conv1x1(f -> C_f) on [features, RGB branch] at full resolution."""

    def __init__(self, cfg: FeatureDPTConfig) -> None:
        super().__init__(cfg)
        f = cfg.features
        del self.fuse
        self.out = nn.Sequential(nn.Conv2d(f + cfg.image_channels, f, 3, 1, 1), nn.ReLU(),
                                 nn.Conv2d(f, cfg.feature_dim, 1))

    def output(self, y: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        H, W = images.shape[-2:]
        y = self._pe(interpolate(y, (H, W)), H, W)
        return self.out(torch.cat([F.relu(y), self.image_branch(images)], dim=1))


def orbit_scene(n: int, size: int, device) -> tuple[Cameras, torch.Tensor, torch.Tensor]:
    """n cameras on an orbit looking at a sphere; returns (cameras, depth, images)."""
    R0, rad = 1.0, 0.4
    f = (size / 2) / math.tan(math.radians(30))
    w2cs = []
    for i in range(n):
        a = 2 * math.pi * i / max(n, 1) * (0.5 if n <= 4 else 1.0)
        c = torch.tensor([R0 * math.sin(a), 0.1, -R0 * math.cos(a)])
        z = -c / c.norm()
        x = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0]), z)
        x = x / x.norm()
        y = torch.linalg.cross(z, x)
        Rm = torch.stack([x, y, z])  # rows: camera axes in world
        w2cs.append(make_w2c(Rm, -Rm @ c))
    K = intrinsics_matrix(torch.full((n,), f), torch.full((n,), f), torch.full((n,), size / 2),
                          torch.full((n,), size / 2))
    cams = Cameras(torch.stack(w2cs), K, size, size)
    o, d = cams.rays()
    b = (o * d).sum(-1)
    disc = b * b - ((o * o).sum(-1) - rad * rad)
    t = -b - disc.clamp_min(0).sqrt()
    hit = disc > 0
    zc = cams.camera_dirs()[..., 2]  # cos of the ray to the axis
    depth = torch.where(hit, t * zc, torch.full_like(t, float("nan")))
    pts = o + t[..., None] * d
    img = (0.5 + 0.4 * torch.sin(8 * pts)).permute(0, 3, 1, 2).clamp(0, 1)
    img = torch.where(hit[:, None], img, torch.full_like(img, 0.8))
    return cams.to(device), depth.to(device), img.to(device)


def _timed(fn, device, repeat, warmup):
    """(last output, median seconds, peak bytes above the start of the last run)."""
    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    out = None
    for _ in range(warmup):
        out = fn()
    ts = []
    for _ in range(repeat):
        sync()
        with PeakMem(device) as pm:
            t0 = time.perf_counter()
            out = fn()
            sync()
            ts.append(time.perf_counter() - t0)
    return out, statistics.median(ts), pm.peak


def bench_one(preset: str, n: int, size: int, device, repeat: int, warmup: int, backend: str,
              compare_backends: bool = False, compare: bool = False, head_only: bool = False) -> dict:
    cfg = VoxelTTOConfig.preset(preset)
    cfg.head.unet.backend = backend
    torch.manual_seed(0)
    model = VoxelTTO(cfg).to(device).eval()
    cams, depth, images = orbit_scene(n, size, device)
    ncams, sim = normalize_cameras(cams)
    depth = depth * sim.s
    x = imagenet_normalize(images)[None]
    w2c_da3, _ = normalize_extrinsics(ncams.w2c[None])
    head = model.head
    r = {"preset": preset, "views": n, "size": size}
    with torch.no_grad():
        if head_only:  # random tokens of the VFM's shapes; the head's cost does not depend on them
            hw = (size // cfg.head.dpt.patch_size) ** 2
            g = torch.Generator(device=device).manual_seed(0)
            feats = [torch.randn(n, hw, cfg.head.dpt.dim_in, generator=g, device=device) for _ in range(4)]
            conf = torch.ones(n, size, size, device=device)
            r["vfm_s"], r["vfm_mem"] = math.nan, 0
        else:
            vfm_out, r["vfm_s"], r["vfm_mem"] = _timed(
                lambda: model.vfm(x, w2c_da3, ncams.K[None], ref_view_strategy="first"),
                device, repeat, warmup)
            feats = [p[0] for p, _ in vfm_out.feats]
            conf = vfm_out.depth_conf[0]
            del vfm_out
        pf, r["dpt_s"], r["dpt_mem"] = _timed(lambda: head.feature_dpt(feats, images), device, repeat, warmup)
        vox, r["voxelize_s"], r["voxelize_mem"] = _timed(
            lambda: head.voxelize(pf, images, depth, conf, ncams), device, repeat, warmup)
        uf, r["unet_s"], r["unet_mem"] = _timed(lambda: head.refine(vox), device, repeat, warmup)
        dec, r["decode_s"], r["decode_mem"] = _timed(lambda: head.decode(uf, vox), device, repeat, warmup)
        if compare:  # the replaced implementations, same inputs, same run
            legacy = LegacyFeatureDPT(head.cfg.dpt).to(device).eval()
            trunk = {k: v for k, v in head.feature_dpt.state_dict().items()
                     if not k.startswith(("out.", "fuse."))}
            legacy.load_state_dict(trunk, strict=False)  # the shared trunk; the output branches differ
            _, r["dpt_legacy_s"], _ = _timed(lambda: legacy(feats, images), device, repeat, warmup)
            del legacy
            with use_subm_impl("gather"):
                _, r["unet_gather_s"], _ = _timed(lambda: head.refine(vox), device, repeat, warmup)
        if compare_backends:  # the same U-Net weights through the other backend, same voxels, same run
            for b in ("torch", "spconv"):
                head.cfg.unet.backend = b
                _, r[f"unet_{b}_s"], _ = _timed(lambda: head.refine(vox), device, repeat, warmup)
            head.cfg.unet.backend = backend
    r["voxels"], r["gaussians"] = len(vox), len(dec.gaussians)
    r["head_s"] = r["dpt_s"] + r["voxelize_s"] + r["unet_s"] + r["decode_s"]
    r["head_share"] = r["head_s"] / (r["head_s"] + r["vfm_s"])
    r["head_over_vfm"] = r["head_s"] / r["vfm_s"]
    r["peak_mem"] = max(r[k] for k in r if k.endswith("_mem"))
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["da3-small", "da3-base"])
    ap.add_argument("--views", nargs="+", type=int, default=[2, 10, 32])
    ap.add_argument("--size", type=int, default=518)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--backend", default="auto", help="sparse backend: auto / torch / spconv")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    ap.add_argument("--compare-backends", action="store_true",
                    help="also time the U-Net on the torch and the spconv backend side by side")
    ap.add_argument("--compare", action="store_true",
                    help="also time the replaced implementations on the same inputs: the full-resolution "
                         "feature-DPT output branch and the gather-table submanifold conv")
    ap.add_argument("--head-only", action="store_true",
                    help="skip the VFM forward (the feature DPT gets random tokens of its shapes, "
                         "confidence 1) for view counts whose VFM forward does not fit the machine; "
                         "VFM columns read nan")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"device {device} ({torch.cuda.get_device_name() if device.type == 'cuda' else 'CPU'}), "
          f"threads {torch.get_num_threads()}, torch {torch.__version__}, "
          f"load average {' / '.join(f'{v:.2f}' for v in os.getloadavg())} (1 / 5 / 15 min)")
    mb = 2**20
    print("| preset | views | VFM s | feat DPT s | lift+vox s | U-Net s | decode s | head / VFM | head share "
          "| voxels | Gaussians | peak MiB (VFM / head stages) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for p in args.presets:
        for n in args.views:
            r = bench_one(p, n, args.size, device, args.repeat, args.warmup, args.backend,
                          args.compare_backends, args.compare, args.head_only)
            head_mem = max(r["dpt_mem"], r["voxelize_mem"], r["unet_mem"], r["decode_mem"])
            print(f"| {p} | {n} | {r['vfm_s']:.3f} | {r['dpt_s']:.3f} | {r['voxelize_s']:.3f} | "
                  f"{r['unet_s']:.3f} | {r['decode_s']:.3f} | {r['head_over_vfm']:.1%} | "
                  f"{r['head_share']:.1%} | {r['voxels']} | {r['gaussians']} | "
                  f"{r['vfm_mem'] / mb:.0f} / {head_mem / mb:.0f} |", flush=True)
            if args.compare:
                old_head = r["head_s"] - r["dpt_s"] - r["unet_s"] + r["dpt_legacy_s"] + r["unet_gather_s"]
                print(f"  same inputs: feature DPT full-res output branch {r['dpt_legacy_s']:.3f} s, current "
                      f"{r['dpt_s']:.3f} s (x{r['dpt_legacy_s'] / r['dpt_s']:.2f}); U-Net subm gather "
                      f"{r['unet_gather_s']:.3f} s, rulebook {r['unet_s']:.3f} s "
                      f"(x{r['unet_gather_s'] / r['unet_s']:.2f}); head / VFM with both replaced ones "
                      f"{old_head / r['vfm_s']:.1%}; load average {os.getloadavg()[0]:.2f}",
                      flush=True)
            if args.compare_backends:
                t, sp = r["unet_torch_s"], r["unet_spconv_s"]
                print(f"  U-Net backends, {r['voxels']} voxels: torch {t:.3f} s, spconv {sp:.3f} s, "
                      f"torch/spconv {t / sp:.2f}", flush=True)


if __name__ == "__main__":
    main()
