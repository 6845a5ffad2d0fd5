"""Long sequences: wall time and memory of windowed reconstruction against the number of views.

    .venv/bin/python bench/long.py                      # 50 100 200 400 views, tiny preset, 112x168
    .venv/bin/python bench/long.py --views 50 100 --preset da3-small --weights random --size 112x168

Each row runs in a fresh process (peak RSS is per process): a procedural video-like trajectory
of N views of one room is ray-cast, then :func:`voxeltto.pipeline.windows.predict_windows` runs
the windowed stages (VFM per window, TTO when ``--posed``, lift into the streaming accumulator)
and the U-Net + decoder on the fused grid. Reported:

* ``s`` wall time of predict_windows, and s / view;
* ``window MB``: the largest RSS rise *within* one window over the RSS at the window's start (the
  window's working memory: VFM activations, features, points), sampled every 5 ms; flat in N is the
  claim;
* ``kept MB``: what grows with N by design, at the end of the loop: the accumulator state (the
  fused grid) plus the per-view depth / confidence / cameras kept for the outputs;
* ``peak MB``: the process's peak RSS (everything, the decoded scene included);
* ``voxels``: the fused grid's size.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, os, sys, threading, time, resource
import torch
torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "1")))
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.pipeline import load_backend
from voxeltto.pipeline import windows as W
from voxeltto.head.voxelize import VoxelAccumulator

n, h, w, K, O, preset, weights, posed = json.loads(sys.argv[1])
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
scene = make_scene(2027, "room")
views = render_views(scene, make_trajectory(scene, n, "video", h, w, seed=2027))
backend = load_backend(preset, None if weights == "none" else weights)
samples, stop = [], threading.Event()
def sample():
    while not stop.is_set():
        samples.append((time.perf_counter(), rss()))
        time.sleep(0.005)
marks = []  # (time, rss) at each window's start
real_add = VoxelAccumulator.add
state = {}
def add(self, cloud):
    real_add(self, cloud)
    state["acc"] = self
VoxelAccumulator.add = add
real_say = W.say
def say(progress, msg):
    marks.append((time.perf_counter(), rss()))
W.say = say
wins = W.plan_windows(n, K, O)
base = rss()
th = threading.Thread(target=sample, daemon=True); th.start()
t0 = time.perf_counter()
marks.append((t0, rss()))
pred, info = W.predict_windows(backend, views.images, wins, views.cameras if posed else None, steps=5,
                               progress=True, max_voxels=int(os.environ["BENCH_MAX_VOXELS"]))
t1 = time.perf_counter()
stop.set(); th.join()
# per window: the samples between its start mark and the next mark
peaks = []
for (ta, ra), (tb, _) in zip(marks, marks[1:]):
    inside = [r for t, r in samples if ta <= t < tb]
    if inside:
        peaks.append(max(inside) - ra)
acc = state["acc"]
kept = acc.state_nbytes() / 2**20 + (pred.depth.numel() + pred.conf.numel()) * 4 / 2**20
print(json.dumps({"views": n, "windows": len(wins), "s": t1 - t0, "window_mb": max(peaks) if peaks else None,
                  "kept_mb": kept, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "voxels": info["voxels"], "gaussians": len(pred.gaussians)}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--size", default="112x168", help="HxW (default 112x168)")
    ap.add_argument("--window", type=int, default=32)
    ap.add_argument("--overlap", type=int, default=8)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--weights", default="none", help="weights spec (default: the preset's bundled)")
    ap.add_argument("--posed", action="store_true", help="TTO per window against the true cameras")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-voxels", type=int, default=None,
                    help="U-Net tile budget in voxels (default: the pipeline's DEFAULT_MAX_VOXELS)")
    ap.add_argument("--table", help="also write the rows as JSON here")
    a = ap.parse_args()
    if a.max_voxels is None:
        from voxeltto.pipeline.windows import DEFAULT_MAX_VOXELS

        a.max_voxels = DEFAULT_MAX_VOXELS
    h, w = (int(x) for x in a.size.lower().split("x"))
    env = dict(os.environ, BENCH_THREADS=str(a.threads), BENCH_MAX_VOXELS=str(a.max_voxels))
    rows = []
    print(f"| views | windows | s | s / view | window MB | kept MB | peak MB | voxels |  "
          f"({a.preset}, {h}x{w}, "
          f"K={a.window}, O={a.overlap}, {'posed' if a.posed else 'unposed'}, {a.threads} thread(s))")
    print("|---|---|---|---|---|---|---|---|")
    for n in a.views:
        arg = json.dumps([n, h, w, a.window, a.overlap, a.preset, a.weights, a.posed])
        r = subprocess.run([sys.executable, "-c", CHILD, arg], capture_output=True, text=True, env=env)
        if r.returncode != 0:
            print(r.stderr[-3000:], file=sys.stderr)
            return 1
        row = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"| {n} | {row['windows']} | {row['s']:.1f} | {row['s'] / n:.3f} | {row['window_mb']:.0f} | "
              f"{row['kept_mb']:.0f} | {row['peak_mb']:.0f} | {row['voxels']} |", flush=True)
    if len(rows) >= 2:
        by = {r["views"]: r for r in rows}
        ns = sorted(by)
        print(f"\ntime {ns[-1]} / {ns[-2]} views: {by[ns[-1]]['s'] / by[ns[-2]]['s']:.2f}x "
              f"(views {ns[-1] / ns[-2]:.2f}x); window MB {ns[-1]} / {ns[0]}: "
              f"{by[ns[-1]]['window_mb'] / by[ns[0]]['window_mb']:.2f}x")
    if a.table:
        with open(a.table, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
