"""Forward-pass timing of the DA3-compatible VFM, side by side with the official DA3 code.

    .venv/bin/python bench/vfm.py                       # ours only
    PYTHONPATH=/tmp/da3pkg .venv/bin/python bench/vfm.py  # + official code, when importable

The official model code imports with only torch + einops + omegaconf + addict, e.g.
``pip install --target /tmp/da3pkg --no-deps depth_anything_3==0.1.1 einops omegaconf addict
antlr4-python3-runtime==4.9.3`` (a bench-only location, never a project dependency).

Both nets get the same random weights (ours -> official with strict key matching) and the same
inputs; each configuration reports the median time of ``--repeat`` runs after one warm-up, the
time ratio ours/official, the largest output difference, and the peak memory (CUDA: allocator
peak; CPU: resident-set peak above the pre-run level, sampled every 2 ms).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import torch

from _common import PeakMem, ensure_exact_rss
from voxeltto.vfm import DA3Config, DA3Net


def _official(variant: str):
    try:
        from depth_anything_3.cfg import create_object, load_config
        from depth_anything_3.registry import MODEL_REGISTRY
    except ImportError:
        return None
    return create_object(load_config(MODEL_REGISTRY[variant]))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _peak(fn, device: torch.device) -> tuple[int, object]:
    with torch.no_grad(), PeakMem(device) as pm:
        out = fn()
    return pm.peak, out


def _time_alternating(fns: list, repeat: int, device: torch.device) -> list[float]:
    """Median seconds per function, runs interleaved (a, b, a, b, ...) so that load drifts on a
    shared machine hit every function alike."""
    times: list[list[float]] = [[] for _ in fns]
    with torch.no_grad():
        for _ in range(repeat):
            for k, fn in enumerate(fns):
                _sync(device)
                t = time.perf_counter()
                fn()
                _sync(device)
                times[k].append(time.perf_counter() - t)
    return [statistics.median(t) for t in times]


def _run_official(off, x: torch.Tensor, dev: torch.device):
    # DA3's API runs the net under bf16 autocast on capable GPUs; on the CPU we compare fp32 with
    # fp32 (DA3's fp16-on-CPU autocast is ~4x slower, see the research notes)
    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dev.type == "cuda"):
        return off(x, None, None, ref_view_strategy="first")


def main() -> None:
    ensure_exact_rss()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", default="da3-small,da3-base")
    ap.add_argument("--views", default="2,4")
    ap.add_argument("--res", default="168x224,280x378", help="HxW list (multiples of 14)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: leave)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    print(f"device {dev} ({torch.cuda.get_device_name() if dev.type == 'cuda' else 'CPU'}), "
          f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print("| variant | views | HxW | ours s | official s | ours/official | max abs diff (depth) | "
          "peak ours MiB | peak official MiB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for variant in args.variants.split(","):
        torch.manual_seed(0)
        ours = DA3Net(DA3Config.preset(variant)).eval().to(dev)
        off = _official(variant)
        if off is not None:
            off.load_state_dict(ours.state_dict(), strict=True)
            off = off.eval().to(dev)
        for s in map(int, args.views.split(",")):
            for res in args.res.split(","):
                H, W = map(int, res.split("x"))
                x = torch.randn(1, s, 3, H, W, generator=torch.Generator().manual_seed(s)).to(dev)
                run_ours = functools.partial(ours, x, ref_view_strategy="first")
                with torch.no_grad():
                    run_ours()  # warm-up (lazy initialisation, allocator growth)
                m_ours, o = _peak(run_ours, dev)
                if off is None:
                    (t_ours,) = _time_alternating([run_ours], args.repeat, dev)
                    print(f"| {variant} | {s} | {H}x{W} | {t_ours:.3f} | n/a | n/a | n/a | "
                          f"{m_ours / 2**20:.0f} | n/a |", flush=True)
                    continue
                run_off = functools.partial(_run_official, off, x, dev)
                with torch.no_grad():
                    run_off()
                m_off, r = _peak(run_off, dev)
                t_ours, t_off = _time_alternating([run_ours, run_off], args.repeat, dev)
                diff = float((o.depth - r["depth"].float()).abs().max())
                print(f"| {variant} | {s} | {H}x{W} | {t_ours:.3f} | {t_off:.3f} | {t_ours / t_off:.2f} | "
                      f"{diff:.1e} | {m_ours / 2**20:.0f} | {m_off / 2**20:.0f} |", flush=True)

if __name__ == "__main__":
    main()
