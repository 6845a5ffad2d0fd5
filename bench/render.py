"""Time and memory of both renderers against Gaussian count and resolution.

    .venv/bin/python bench/render.py                  # default grid, CPU reference
    .venv/bin/python bench/render.py --quick          # small grid (a minute)
    .venv/bin/python bench/render.py --device cuda    # + the Triton R kernel side by side
    .venv/bin/python bench/render.py --head 300000 --res 224 518   # compiled CPU vs reference

``--head N``: a head-like scene instead of uniform noise: N Gaussians lifted from every pixel of
ray-cast views of procedural room 7 (224 x 224, pixel-footprint scales flattened along the view
ray, opacities 0.5-0.95, SH degree 2 from the pixel colours), rendered from a held-out camera of
the same trajectory (intrinsics scaled for each ``--res``). Reference ("torch") and compiled
("numba") side by side, forward (R expected depth, V with median depth) and forward + backward
(loss on rgb + depth), one fresh subprocess per row, the fastest of ``--timed`` calls (at least 2)
after the kernels are loaded; the compiled rows also with 2 threads.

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


def head_scene(n: int, device: str, seed: int = 7):
    """(Gaussians, render camera at 224 px) lifted from a ray-cast procedural room (cached in /tmp)."""
    import math
    from pathlib import Path

    from voxeltto.core import Cameras, Gaussians, rgb_to_sh
    from voxeltto.core.geometry import backproject_depth
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views

    path = Path("/tmp") / f"voxeltto_bench_head_{seed}_{n}.pt"
    if not path.is_file():
        n_lift = math.ceil(n / (224 * 224 * 0.95)) + 1
        scene = make_scene(seed, "room")
        cams = make_trajectory(scene, n_lift + 1, "video", 224, 224, seed=seed)
        lift = [i for i in range(n_lift + 1) if i != n_lift // 2]
        views = render_views(scene, cams[lift])
        keep = views.depths > 0
        pts = backproject_depth(views.depths.clamp_min(1e-3), views.cameras.K, views.cameras.w2c)[keep]
        rgb = views.images.permute(0, 2, 3, 1)[keep]
        z = views.depths[keep]
        fx = views.cameras.K[:, 0, 0][:, None, None].expand_as(views.depths)[keep]
        g = torch.Generator().manual_seed(seed)
        sel = torch.randperm(len(pts), generator=g)[:n]
        pts, rgb, z, fx = pts[sel], rgb[sel], z[sel], fx[sel]
        foot = (z / fx)[:, None]
        scales = foot * torch.empty(len(pts), 3).uniform_(0.6, 1.4, generator=g)
        scales[:, 2] *= 0.2  # flattened (surfels), random orientations
        sh = torch.zeros(len(pts), 9, 3)
        sh[:, 0] = rgb_to_sh(rgb)
        sh[:, 1:] = 0.05 * torch.randn(len(pts), 8, 3, generator=g)
        gs = Gaussians(pts, torch.randn(len(pts), 4, generator=g), scales,
                       0.5 + 0.45 * torch.rand(len(pts), generator=g), sh)
        cam = cams[[n_lift // 2]]
        torch.save({"g": [gs.means, gs.quats, gs.scales, gs.opacities, gs.sh], "w2c": cam.w2c, "K": cam.K},
                   path)
    d = torch.load(path, weights_only=True)
    return Gaussians(*d["g"]).to(device), Cameras(d["w2c"], d["K"], 224, 224).to(device)


def head_camera(cam224, res: int):
    from voxeltto.core import Cameras

    K = cam224.K.clone()
    K[:, :2] *= res / 224.0
    return Cameras(cam224.w2c, K, res, res)


def camera(res: int, device: str):
    from voxeltto.core import Cameras, intrinsics_matrix

    f = res / 2.0
    K = intrinsics_matrix(torch.tensor(f), torch.tensor(f), torch.tensor(res / 2.0), torch.tensor(res / 2.0))
    return Cameras(torch.eye(4)[None], K[None], res, res).to(device)


def run_one(mode: str, impl: str, n: int, res: int, device: str, backward: bool, head: bool = False,
            timed: int = 1) -> dict:
    from voxeltto.render import render

    if head:
        gs, cam224 = head_scene(n, device)
        cam = head_camera(cam224, res)
    else:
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
    if impl == "numba":  # load the compiled kernels (from numba's on-disk cache after the first run)
        from voxeltto.core import Gaussians as G_

        tiny = G_(*(t[:50].detach() for t in (gs.means, gs.quats, gs.scales, gs.opacities, gs.sh)))
        with torch.set_grad_enabled(backward):
            w = [t.clone().requires_grad_(backward) for t in (tiny.means, tiny.quats, tiny.scales,
                                                                 tiny.opacities, tiny.sh)]
            o = render(G_(*w), head_camera(cam, 32) if head else camera(32, device), mode=mode, impl=impl)
            if backward:
                (o.rgb.sum() + o.depth.sum()).backward()
    t_cpu, t_wall = time.process_time(), time.perf_counter()
    with PeakMem() as mem, torch.set_grad_enabled(backward):
        out = step()
        if cuda:
            torch.cuda.synchronize()
    cpu_s, wall_s = time.process_time() - t_cpu, time.perf_counter() - t_wall
    for _ in range(timed - 1):  # the fastest of ``timed`` calls (a shared machine only adds time)
        if backward:
            for p in params:
                p.grad = None
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        with torch.set_grad_enabled(backward):
            step()
            if cuda:
                torch.cuda.synchronize()
        cpu_s, wall_s = min(cpu_s, time.process_time() - t_cpu), min(wall_s, time.perf_counter() - t_wall)
    res_d = {"cpu_s": cpu_s, "wall_s": wall_s,
             "peak_mb": (torch.cuda.max_memory_allocated() if cuda else mem.peak) / 2**20,
             "alpha_mean": float(out.alpha.detach().mean()),
             "n_contrib_mean": float(out.n_contrib.float().mean()),
             "impl_ran": out.impl}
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
    ap.add_argument("--head", type=int, default=None, metavar="N",
                    help="compiled vs reference on a head-like scene of N Gaussians (see above)")
    ap.add_argument("--res", type=int, nargs="+", default=[224, 518], help="resolutions for --head")
    ap.add_argument("--table", default=None, metavar="JSON",
                    help="print the --head table of a saved --out file")
    ap.add_argument("--timed", type=int, default=1,
                    help="timed calls per row after the first (--head: default 2); the fastest is reported, "
                         "peak memory is the first call's")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.one:
        mode, impl, n, res, bwd, *head = args.one.split(",")
        row = run_one(mode, impl, int(n), int(res), args.device, bwd == "1", bool(head), args.timed)
        print(json.dumps(row))
        return
    if args.table:
        with open(args.table) as f:
            rows = json.load(f)
        print_head_table(args.head or 0, rows)
        return
    if args.head:
        head_table(args)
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


def print_head_table(n: int, rows: list[dict]) -> None:
    """The --head table: 1-thread speed-up in CPU (process) time, robust to other load on the box;
    the 2-thread scaling in wall time (process time adds the threads up)."""
    print(f"\nhead-like scene, {n} Gaussians; speed-up = reference / compiled, both 1 thread, CPU time")
    print("| res | pass | mode | reference cpu s | compiled cpu s | speed-up | compiled wall s 1 thr / 2 thr "
          "| 2 thr speed-up | ref peak MiB | compiled peak MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ref, c1, c2 = r["torch"], r["numba_1"], r["numba_2"]
        print(f"| {r['res']} | {'fwd+bwd' if r['backward'] else 'fwd'} | {r['mode']} | {ref['cpu_s']:.2f} | "
              f"{c1['cpu_s']:.3f} | {ref['cpu_s'] / c1['cpu_s']:.1f}x | "
              f"{c1['wall_s']:.3f} / {c2['wall_s']:.3f} | "
              f"{c1['wall_s'] / c2['wall_s']:.2f}x | {ref['peak_mb']:.0f} | {c1['peak_mb']:.0f} |")


def head_table(args) -> None:
    """Compiled (numba) vs reference (torch) on the head-like scene, one subprocess per row."""
    head_scene(args.head, "cpu")  # build the cached scene once, outside the timed runs

    def one(mode, impl, res, bwd, threads):
        cmd = [sys.executable, __file__, "--one", f"{mode},{impl},{args.head},{res},{int(bwd)},head",
               "--threads", str(threads), "--timed", str(max(args.timed, 2))]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            print(p.stderr[-3000:], file=sys.stderr)
            raise SystemExit(f"row failed: {cmd}")
        r = json.loads(p.stdout.strip().splitlines()[-1])
        assert r["impl_ran"] == impl, r
        print(f"  {mode} {impl:5s} {res}px {'fwd+bwd' if bwd else 'fwd'} {threads} thr: "
              f"cpu {r['cpu_s']:.3f}s wall {r['wall_s']:.3f}s peak {r['peak_mb']:.0f} MiB", flush=True)
        return r

    rows = []
    for res in args.res:
        for bwd in (False, True):
            for mode in "RV":
                ref = one(mode, "torch", res, bwd, 1)
                c1 = one(mode, "numba", res, bwd, 1)
                c2 = one(mode, "numba", res, bwd, 2)
                rows.append((res, bwd, mode, ref, c1, c2))
    print_head_table(args.head, [{"res": r[0], "backward": r[1], "mode": r[2], "torch": r[3], "numba_1": r[4],
                                  "numba_2": r[5]} for r in rows])
    if args.out:
        from voxeltto.io.atomic import atomic_write_text

        atomic_write_text(args.out, json.dumps([{"res": r[0], "backward": r[1], "mode": r[2], "torch": r[3],
                                                 "numba_1": r[4], "numba_2": r[5]} for r in rows], indent=1))


if __name__ == "__main__":
    main()
