"""Long sequences: wall time and memory of windowed reconstruction against the number of views.

    .venv/bin/python bench/long.py                      # 50 100 200 400 views, tiny preset, 112x168
    .venv/bin/python bench/long.py --views 50 100 --preset da3-small --weights random --size 112x168

Each row runs in a fresh process (peak RSS is per process): a procedural video-like trajectory
of N views of one room is ray-cast in one process and written to disk (a
:class:`~voxeltto.core.viewstack.ViewStack`), then, in another,
:func:`voxeltto.pipeline.windows.predict_windows` runs the windowed stages (VFM per window, TTO
when ``--posed``, lift into the streaming accumulator) and the U-Net + decoder on the fused grid.
In memory (the default) the views are read into one tensor first, as ``reconstruct`` loads them;
``--out-of-core`` passes the stack itself and a spill folder, so the images, the per-view depth
and confidence, the fused grid and the decoded scene stay on disk. Reported:

* ``s`` wall time of predict_windows, and s / view;
* ``window MB``: the largest RSS rise *within* one window over the RSS at the window's start (the
  window's working memory: VFM activations, features, points), sampled every 5 ms; flat in N is the
  claim;
* ``kept MB``: what grows with N by design, at the end of the loop: the accumulator state (the
  fused grid) plus the per-view depth / confidence / cameras kept for the outputs; out of core,
  ``disk MB``: the spill folder's size at the end (the same state, and the decoded scene);
* ``decode MB``: the RSS rise during the U-Net + decoder of the fused grid (after the last
  progress line), over the RSS when it starts;
* ``peak MB``: the process's peak RSS (everything, the decoded scene included);
* ``voxels``: the fused grid's size.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

RENDER = r"""
import json, os, sys
import numpy as np, torch
torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "1")))
from voxeltto.core.viewstack import ViewStack
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
n, h, w, folder = json.loads(sys.argv[1])
scene = make_scene(2027, "room")
views = render_views(scene, make_trajectory(scene, n, "video", h, w, seed=2027))
stack = ViewStack(folder, "images", n, (3, h, w))
stack[list(range(n))] = views.images.float()
np.save(os.path.join(folder, "w2c.npy"), views.cameras.w2c.double().numpy())
np.save(os.path.join(folder, "K.npy"), views.cameras.K.double().numpy())
"""

CHILD = r"""
import json, os, sys, threading, time, resource
import numpy as np, torch
torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "1")))
from voxeltto.core import Cameras
from voxeltto.core.viewstack import ViewStack
from voxeltto.pipeline import load_backend
from voxeltto.pipeline import windows as W
from voxeltto.head.voxelize import VoxelAccumulator

n, h, w, K, O, preset, weights, posed, folder, ooc = json.loads(sys.argv[1])
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
images = ViewStack(folder, "images", n, (3, h, w))
if not ooc:  # in memory: all views as one tensor, as reconstruct loads them
    images = images[:]
cams = Cameras(torch.from_numpy(np.load(os.path.join(folder, "w2c.npy"))).float(),
               torch.from_numpy(np.load(os.path.join(folder, "K.npy"))).float(), h, w)
backend = load_backend(preset, None if weights == "none" else weights)
stop = threading.Event()
marks = []  # rss at each window's start
highs = {}  # the highest rss sampled after each mark (no sample list: it would grow with the run)
def sample():
    while not stop.is_set():
        k = len(marks) - 1
        highs[k] = max(highs.get(k, 0.0), rss())
        time.sleep(0.005)
real_add = VoxelAccumulator.add
state = {}
def add(self, cloud):
    real_add(self, cloud)
    state["acc"] = self
VoxelAccumulator.add = add
def say(progress, msg):
    marks.append(rss())
W.say = say
wins = W.plan_windows(n, K, O)
th = threading.Thread(target=sample, daemon=True); th.start()
t0 = time.perf_counter()
marks.append(rss())
spill = os.path.join(folder, "spill") if ooc else None
pred, info = W.predict_windows(backend, images, wins, cams if posed else None, steps=5,
                               progress=True, max_voxels=int(os.environ["BENCH_MAX_VOXELS"]), spill=spill)
t1 = time.perf_counter()
stop.set(); th.join()
peaks = [highs[k] - marks[k] for k in range(len(marks) - 1) if k in highs]  # per window, over its start
last = len(marks) - 1  # after the last progress line: the decode (U-Net + decoder)
decode = highs.get(last, marks[last]) - marks[last]
if ooc:
    kept = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(spill) for f in fs) / 2**20
else:
    kept = state["acc"].state_nbytes() / 2**20 + (pred.depth.numel() + pred.conf.numel()) * 4 / 2**20
print(json.dumps({"views": n, "windows": len(wins), "s": t1 - t0, "window_mb": max(peaks) if peaks else None,
                  "kept_mb": kept, "decode_mb": decode,
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "voxels": info["voxels"], "gaussians": len(pred.scene) if ooc else len(pred.gaussians)}))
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
    ap.add_argument("--out-of-core", action="store_true",
                    help="predict_windows(spill=...): images, per-view state, grid and scene on disk")
    ap.add_argument("--table", help="also write the rows as JSON here")
    a = ap.parse_args()
    if a.max_voxels is None:
        from voxeltto.pipeline.windows import DEFAULT_MAX_VOXELS

        a.max_voxels = DEFAULT_MAX_VOXELS
    h, w = (int(x) for x in a.size.lower().split("x"))
    env = dict(os.environ, BENCH_THREADS=str(a.threads), BENCH_MAX_VOXELS=str(a.max_voxels))
    rows = []
    kept = "disk MB" if a.out_of_core else "kept MB"
    print(f"| views | windows | s | s / view | window MB | decode MB | {kept} | peak MB | voxels |  "
          f"({a.preset}, {h}x{w}, K={a.window}, O={a.overlap}, {'posed' if a.posed else 'unposed'}, "
          f"{'out of core' if a.out_of_core else 'in memory'}, {a.threads} thread(s))")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in a.views:
        with tempfile.TemporaryDirectory(prefix="voxeltto-long-") as folder:
            r = subprocess.run([sys.executable, "-c", RENDER, json.dumps([n, h, w, folder])],
                               capture_output=True, text=True, env=env)
            if r.returncode == 0:
                arg = json.dumps([n, h, w, a.window, a.overlap, a.preset, a.weights, a.posed, folder,
                                  a.out_of_core])
                r = subprocess.run([sys.executable, "-c", CHILD, arg], capture_output=True, text=True,
                                   env=env)
        if r.returncode != 0:
            print(r.stderr[-3000:], file=sys.stderr)
            return 1
        row = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"| {n} | {row['windows']} | {row['s']:.1f} | {row['s'] / n:.3f} | {row['window_mb']:.0f} | "
              f"{row['decode_mb']:.0f} | {row['kept_mb']:.0f} | {row['peak_mb']:.0f} | {row['voxels']} |",
              flush=True)
    if len(rows) >= 2:
        by = {r["views"]: r for r in rows}
        ns = sorted(by)
        print(f"\ntime {ns[-1]} / {ns[-2]} views: {by[ns[-1]]['s'] / by[ns[-2]]['s']:.2f}x "
              f"(views {ns[-1] / ns[-2]:.2f}x); window MB {ns[-1]} / {ns[0]}: "
              f"{by[ns[-1]]['window_mb'] / by[ns[0]]['window_mb']:.2f}x; peak MB {ns[-1]} / {ns[0]}: "
              f"{by[ns[-1]]['peak_mb'] / by[ns[0]]['peak_mb']:.2f}x; time {ns[-1]} / {ns[0]}: "
              f"{by[ns[-1]]['s'] / by[ns[0]]['s']:.2f}x (views {ns[-1] / ns[0]:.0f}x)")
    if a.table:
        with open(a.table, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
