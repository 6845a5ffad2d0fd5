"""Time and memory of both renderers against Gaussian count and resolution.

    .venv/bin/python bench/render.py                  # default grid, CPU reference
    .venv/bin/python bench/render.py --quick          # small grid (a minute)
    .venv/bin/python bench/render.py --device cuda    # + the Triton R kernel side by side

Each configuration runs in a fresh subprocess (so the CPU peak resident memory is its own) and
reports CPU time (process time, robust on a shared machine), wall time and peak memory (CUDA:
allocator peak; CPU: resident-set peak above the pre-run level) for forward only and forward +
backward. The scene is seeded: means uniform in [-2, 2]^2 x [3, 7] in front of a camera with a
90 degree field of view, log-uniform scales in [e^-5, e^-2.5], opacities in [0.1, 0.9], SH degree 1.
The V/R time ratio is V (with median depth) over R (with expected depth) measured side by side.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import torch

from _common import PeakMem


def scene(n: int, device: str, seed: int = 0):
    from voxeltto.core import Gaussians

    g = torch.Generator().manual_seed(seed)
    means = torch.stack([4 * torch.rand(n, generator=g) - 2, 4 * torch.rand(n, generator=g) - 2,
                         3 + 4 * torch.rand(n, generator=g)], -1)
    scales = torch.exp(torch.empty(n, 3).uniform_(-5.0, -2.5, generator=g))
    gs = Gaussians(means, torch.randn(n, 4, generator=g), scales, 0.1 + 0.8 * torch.rand(n, generator=g),
                   0.3 * torch.randn(n, 4, 3, generator=g))
    return gs.to(device)


def camera(res: int, device: str):
    from voxeltto.core import Cameras, intrinsics_matrix

    f = res / 2.0
    K = intrinsics_matrix(torch.tensor(f), torch.tensor(f), torch.tensor(res / 2.0), torch.tensor(res / 2.0))
    return Cameras(torch.eye(4)[None], K[None], res, res).to(device)


def run_one(mode: str, impl: str, n: int, res: int, device: str, backward: bool) -> dict:
    from voxeltto.render import render

    gs = scene(n, device)
    cam = camera(res, device)
    if backward:
        params = [p.requires_grad_(True) for p in (gs.means, gs.quats, gs.scales, gs.opacities, gs.sh)]
        from voxeltto.core import Gaussians

        gs = Gaussians(*params)
    cuda = device == "cuda"

    def step():
        out = render(gs, cam, mode=mode, impl=impl)
        if backward:
            loss = out.rgb.sum() + out.depth.sum()
            loss.backward()
        return out

    if cuda:  # warm-up (Triton compilation, allocator)
        step()
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t_cpu, t_wall = time.process_time(), time.perf_counter()
    with PeakMem() as mem, torch.set_grad_enabled(backward):
        out = step()
        if cuda:
            torch.cuda.synchronize()
    res_d = {"cpu_s": time.process_time() - t_cpu, "wall_s": time.perf_counter() - t_wall,
             "peak_mb": (torch.cuda.max_memory_allocated() if cuda else mem.peak) / 2**20,
             "alpha_mean": float(out.alpha.mean()), "n_contrib_mean": float(out.n_contrib.float().mean())}
    if mode == "V":
        res_d["valid_frac"] = float(out.valid.float().mean())
    return res_d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="JSON file for the results (written atomically)")
    ap.add_argument("--ratio", default=None, metavar="N,RES",
                    help="only the V/R goal: R and V alternately --repeat times at N Gaussians, RES px")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.one:
        mode, impl, n, res, bwd = args.one.split(",")
        print(json.dumps(run_one(mode, impl, int(n), int(res), args.device, bwd == "1")))
        return
    if args.ratio:
        n, res = (int(v) for v in args.ratio.split(","))
        ratios = []
        for _ in range(args.repeat):
            t = {}
            for mode in "RV":
                cmd = [sys.executable, __file__, "--one", f"{mode},torch,{n},{res},0",
                       "--device", args.device, "--threads", str(args.threads)]
                p = subprocess.run(cmd, capture_output=True, text=True, check=True)
                t[mode] = json.loads(p.stdout.strip().splitlines()[-1])["cpu_s"]
            ratios.append(t["V"] / t["R"])
            print(f"N={n} {res}px  R {t['R']:.2f}s  V {t['V']:.2f}s  V/R {ratios[-1]:.2f}", flush=True)
        print(f"median V/R over {len(ratios)} pairs: {sorted(ratios)[len(ratios) // 2]:.2f}")
        return
    if args.quick:
        grid = [(2000, 64), (10000, 64), (10000, 128)]
        bwd_cfg = [(2000, 64)]
    else:
        grid = [(10000, 128), (30000, 128), (100000, 128), (30000, 64), (30000, 256), (100000, 256)]
        bwd_cfg = [(10000, 128), (30000, 128)]
    impls = ["torch"] + (["triton"] if args.device == "cuda" else [])
    rows = []
    for bwd in (False, True):
        for n, res in (bwd_cfg if bwd else grid):
            for impl in impls:
                for mode in "RV":
                    if impl == "triton" and mode == "V":
                        continue  # V has no Triton kernel: it always runs the reference
                    cmd = [sys.executable, __file__, "--one", f"{mode},{impl},{n},{res},{int(bwd)}",
                           "--device", args.device, "--threads", str(args.threads)]
                    p = subprocess.run(cmd, capture_output=True, text=True)
                    if p.returncode != 0:
                        print(p.stderr[-2000:], file=sys.stderr)
                        continue
                    r = json.loads(p.stdout.strip().splitlines()[-1])
                    r.update(mode=mode, impl=impl, n=n, res=res, backward=bwd)
                    rows.append(r)
                    print(f"{mode} {impl:6s} N={n:6d} {res:4d}px {'fwd+bwd' if bwd else 'fwd    '} "
                          f"cpu {r['cpu_s']:7.2f}s wall {r['wall_s']:7.2f}s peak {r['peak_mb']:8.1f} MiB "
                          f"alpha {r['alpha_mean']:.3f} n {r['n_contrib_mean']:.1f}", flush=True)
    print("\n| N | res | pass | impl | R cpu s | V cpu s | V/R cpu | R peak MiB | V peak MiB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for bwd in (False, True):
        for n, res in (bwd_cfg if bwd else grid):
            for impl in impls:
                key = (n, res, bwd, impl)
                sel = {r["mode"]: r for r in rows if (r["n"], r["res"], r["backward"], r["impl"]) == key}
                if "R" not in sel:
                    continue
                rr, vv = sel["R"], sel.get("V")
                ratio = f"{vv['cpu_s'] / rr['cpu_s']:.2f}" if vv else "-"
                print(f"| {n} | {res} | {'fwd+bwd' if bwd else 'fwd'} | {impl} | {rr['cpu_s']:.2f} | "
                      f"{vv['cpu_s'] if vv else float('nan'):.2f} | {ratio} | {rr['peak_mb']:.0f} | "
                      f"{vv['peak_mb'] if vv else float('nan'):.0f} |")
    if args.out:
        from voxeltto.io.atomic import atomic_write_text

        atomic_write_text(args.out, json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
