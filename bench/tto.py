"""Time of one TTO step against one plain forward pass of the VFM (random weights).

    .venv/bin/python bench/tto.py [--variants da3-small,da3-base] [--views 4,10] [--res 168x224]

A TTO step = camera branch from the cached frozen prefix (adapted blocks + camera decoder),
the pose/intrinsics loss, backward into the LoRA adapters and an Adam step. The plain forward is
the whole network (all blocks + DualDPT + camera decoder) without gradients. The prefix (blocks
before the first adapted one) is timed separately: it runs once per scene. Runs are interleaved
(forward, step, forward, step, ...) and the medians reported, with the peak memory of each
(CUDA: allocator peak; CPU: resident-set peak above the level before the run).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import PeakMem, ensure_exact_rss  # noqa: E402
from vfm import _sync  # noqa: E402
from voxeltto.core.cameras import Cameras, intrinsics_matrix  # noqa: E402
from voxeltto.core.geometry import make_w2c, quat_to_rotmat  # noqa: E402
from voxeltto.tto import TTOConfig  # noqa: E402
from voxeltto.tto.align import to_homogeneous  # noqa: E402
from voxeltto.tto.losses import tto_loss  # noqa: E402
from voxeltto.vfm import DA3Config, DA3Net  # noqa: E402
from voxeltto.vfm.lora import add_lora, frozen_prefix  # noqa: E402


def _cams(n: int, H: int, W: int) -> Cameras:
    g = torch.Generator().manual_seed(0)
    q = torch.tensor([1.0, 0, 0, 0]) + 0.1 * torch.randn(n, 4, generator=g)
    K = intrinsics_matrix(torch.full((n,), 0.8 * W), torch.full((n,), 0.8 * W), torch.full((n,), W / 2),
                          torch.full((n,), H / 2))
    return Cameras(make_w2c(quat_to_rotmat(q), torch.randn(n, 3, generator=g)), K, H, W)


def measure(net, x, cams, cfg, repeat, dev) -> tuple[float, float, float, int, int]:
    """(forward s, step s, prefix s, forward peak bytes, step peak bytes)."""
    H, W = x.shape[-2:]
    adapters = add_lora(net, rank=cfg.rank)
    opt = torch.optim.Adam(adapters.parameters(), lr=cfg.lr)
    _sync(dev)
    t0 = time.perf_counter()
    prefix = frozen_prefix(net, x, ref_view_strategy="first")
    _sync(dev)
    t_prefix = time.perf_counter() - t0

    def forward():
        with torch.no_grad():
            return net(x, ref_view_strategy="first")

    def step():
        _, w2c, K = net.predict_pose(prefix)
        loss, _ = tto_loss(to_homogeneous(w2c[0]), K[0], cams.w2c, cams.K, (H, W), cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    forward()
    step()  # warm-up both
    with PeakMem(dev) as pm_f:
        forward()
    with PeakMem(dev) as pm_s:
        step()
    tf, ts = [], []
    for _ in range(repeat):
        for fn, acc in ((forward, tf), (step, ts)):
            _sync(dev)
            t = time.perf_counter()
            fn()
            _sync(dev)
            acc.append(time.perf_counter() - t)
    return statistics.median(tf), statistics.median(ts), t_prefix, pm_f.peak, pm_s.peak


def main() -> None:
    ensure_exact_rss()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", default="da3-small,da3-base")
    ap.add_argument("--views", default="4,10")
    ap.add_argument("--res", default="168x224")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    H, W = map(int, args.res.split("x"))
    print(f"device {dev} ({torch.cuda.get_device_name() if dev.type == 'cuda' else 'CPU'}), "
          f"torch {torch.__version__}, threads {torch.get_num_threads()}, {H}x{W}")
    print("| variant | views | forward s | TTO step s | step/forward | prefix s (once) | "
          "peak forward MiB | peak step MiB |")
    print("|---|---|---|---|---|---|---|---|")
    cfg = TTOConfig(progress=False)
    for variant in args.variants.split(","):
        torch.manual_seed(0)
        net = DA3Net(DA3Config.preset(variant)).eval().to(dev)
        for n in map(int, args.views.split(",")):
            x = torch.randn(1, n, 3, H, W, generator=torch.Generator().manual_seed(n)).to(dev)
            f, s, t_prefix, m_f, m_s = measure(net, x, _cams(n, H, W).to(dev), cfg, args.repeat, dev)
            print(f"| {variant} | {n} | {f:.3f} | {s:.3f} | {s / f:.2f} | {t_prefix:.3f} | "
                  f"{m_f / 2**20:.0f} | {m_s / 2**20:.0f} |", flush=True)

if __name__ == "__main__":
    main()
