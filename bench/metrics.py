"""Metric and export timings, side by side with the reference implementations where they exist.

    .venv/bin/python bench/metrics.py            # small sizes (shared CPU)
    .venv/bin/python bench/metrics.py --size 2   # every size x2

* SSIM: ours (torch, batched separable 'valid' blur) vs ``skimage.metrics.structural_similarity``
  per image; reports the largest difference too.
* LPIPS-VGG: ours vs the ``lpips`` package (when importable with a real torchvision) on the same
  weights; otherwise ours alone on generated weights.
* Nearest distances: scipy cKDTree (ours) vs a chunked brute-force ``torch.cdist``.
* DTU thinning (0.2 mm greedy radius downsampling) and PLY / .splat write + read throughput.

Each figure is the median of ``--repeat`` runs after one warm-up.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from _common import median_time


def bench_ssim(size: int, repeat: int) -> list[str]:
    from skimage.metrics import structural_similarity

    from voxeltto.metrics import ssim

    n, h, w = 4, 128 * size, 128 * size
    g = torch.Generator().manual_seed(0)
    a = torch.rand(n, 3, h, w, generator=g)
    b = (a + 0.1 * torch.randn(n, 3, h, w, generator=g)).clamp(0, 1)

    def sk():
        return [structural_similarity(x.numpy(), y.numpy(), gaussian_weights=True, sigma=1.5,
                                      use_sample_covariance=False, data_range=1.0, channel_axis=0)
                for x, y in zip(a, b)]

    t_ours = median_time(lambda: ssim(a, b), repeat)
    t_sk = median_time(sk, repeat)
    diff = float(np.abs(ssim(a, b).double().numpy() - np.array(sk())).max())
    return [f"| SSIM {n}x3x{h}x{w} float32 | {t_ours * 1e3:.1f} ms | skimage {t_sk * 1e3:.1f} ms | "
            f"{t_ours / t_sk:.2f} | max diff {diff:.1e} |"]


def bench_lpips(size: int, repeat: int) -> list[str]:
    from voxeltto.metrics import LPIPSVGG
    chans = [64, 64, 128, 128, 256, 256, 256, 512, 512, 512, 512, 512, 512]
    vgg, cin = [], 3
    g = torch.Generator().manual_seed(0)
    for c in chans:
        vgg.append((torch.randn(c, cin, 3, 3, generator=g) * (2 / (9 * cin)) ** 0.5, torch.zeros(c)))
        cin = c
    lins = [torch.rand(1, c, 1, 1, generator=g) for c in [64, 128, 256, 512, 512]]
    net = LPIPSVGG().load_parts(vgg, lins)
    x = torch.rand(1, 3, 128 * size, 128 * size, generator=g)
    y = torch.rand(1, 3, 128 * size, 128 * size, generator=g)
    with torch.no_grad():
        t_ours = median_time(lambda: net(x, y), repeat)
    row = f"| LPIPS-VGG 1x3x{128 * size}x{128 * size} float32, no grad | {t_ours * 1e3:.0f} ms |"
    try:
        _ensure_torchvision_layout()
        import lpips

        # timing only: the trunk weights differ from ours, the layer shapes are the same
        ref = lpips.LPIPS(net="vgg", pretrained=True, pnet_rand=True, verbose=False)
        with torch.no_grad():
            t_ref = median_time(lambda: ref(x, y, normalize=True), repeat)
        row += f" lpips {t_ref * 1e3:.0f} ms | {t_ours / t_ref:.2f} | same architecture, own weights |"
    except ImportError as e:
        row += f" lpips not installed ({e}) | - | |"
    return [row]


def _ensure_torchvision_layout() -> None:
    """lpips imports torchvision for vgg16().features only; where torchvision is missing or broken
    (its PyPI wheel does not load beside torch 2.13+cpu) provide that layer list."""
    import sys
    import types

    try:
        import torchvision  # noqa: F401
        return
    except Exception:
        pass
    nn = torch.nn

    def vgg16(*args, **kwargs):
        layers, cin = [], 3
        for v in [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(cin, v, 3, padding=1), nn.ReLU(inplace=True)]
                cin = v
        return types.SimpleNamespace(features=nn.Sequential(*layers))

    tv = types.ModuleType("torchvision")
    tv.models = types.ModuleType("torchvision.models")
    tv.models.vgg16 = vgg16
    sys.modules["torchvision"] = tv
    sys.modules["torchvision.models"] = tv.models


def bench_nn(size: int, repeat: int) -> list[str]:
    from voxeltto.metrics.chamfer import nearest_distances, radius_downsample

    rng = np.random.default_rng(0)
    n = 20_000 * size
    a, b = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)

    def brute():
        return torch.cat([torch.cdist(ta[i: i + 2048], tb).min(1).values for i in range(0, n, 2048)])

    t_kd = median_time(lambda: nearest_distances(a, b), repeat)
    t_bf = median_time(brute, 1)
    diff = float(np.abs(nearest_distances(a, b) - brute().numpy()).max())
    pts = rng.uniform(0, 20 * size ** (1 / 3), size=(100_000 * size, 3))
    t_ds = median_time(lambda: radius_downsample(pts, 0.2), 1)
    return [f"| nearest distances {n} -> {n} (float64) | {t_kd * 1e3:.0f} ms | "
            f"brute cdist {t_bf * 1e3:.0f} ms | {t_kd / t_bf:.3f} | max diff {diff:.1e} |",
            f"| DTU 0.2 mm thinning of {len(pts)} points | {t_ds * 1e3:.0f} ms | - | - | |"]


def bench_io(size: int, repeat: int) -> list[str]:
    from voxeltto.core.gaussians import Gaussians
    from voxeltto.io.ply import read_ply, write_ply
    from voxeltto.io.splat import write_splat

    n = 100_000 * size
    g = torch.Generator().manual_seed(0)
    gs = Gaussians(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g),
                   torch.rand(n, 3, generator=g) + 0.01, torch.rand(n, generator=g),
                   torch.randn(n, 16, 3, generator=g))
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "s.ply"
        t_w = median_time(lambda: write_ply(p, gs), repeat)
        t_r = median_time(lambda: read_ply(p), repeat)
        mb = p.stat().st_size / 2**20
        t_s = median_time(lambda: write_splat(Path(d) / "s.splat", gs), repeat)
    return [f"| PLY write {n} Gaussians, SH deg 3 ({mb:.0f} MiB) | {t_w * 1e3:.0f} ms | - | - | |",
            f"| PLY read, same file | {t_r * 1e3:.0f} ms | - | - | |",
            f"| .splat write, same Gaussians | {t_s * 1e3:.0f} ms | - | - | |"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1, help="size multiplier (default 1)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (default 1: on an oversubscribed machine OpenMP spinning "
                         "makes 2+ threads many times slower)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
    print("| case | ours | reference | ratio ours/ref | note |")
    print("|---|---|---|---|---|")
    for fn in (bench_ssim, bench_lpips, bench_nn, bench_io):
        for row in fn(args.size, args.repeat):
            print(row, flush=True)


if __name__ == "__main__":
    main()
