"""Which tool for the compiled CPU renderers: one kernel written three ways, measured side by side.

    .venv/bin/python bench/render_tools.py            # needs warp-lang (pip install warp-lang)

The kernel is R's per-pixel stage on the head-like scene of ``bench/render.py --head`` (300 k
Gaussians, 224 x 224): for every pixel, the Gaussians of its 16 x 16 tile's list in camera-z order,
alpha = o exp(power) of the EWA conic with the 1/255 skip and the 0.99 clamp, front-to-back
compositing with termination at T < 1e-4 -> rgb, log T, expected depth. The inputs (packed rows,
boxes, tile lists) come from the project's own compiled per-Gaussian stage, so all three see the
same numbers; the outputs are checked against each other. Candidates:

- numba: ``@njit(parallel=True)``, prange over tiles (what the project uses);
- C++: ``torch.utils.cpp_extension.load_inline``, OpenMP over tiles, -O3 -march=native (needs a
  compiler on the user's machine at first use);
- NVIDIA Warp: ``@wp.kernel``, one thread per pixel (the same source would run on CUDA).

Each is timed after a warm-up call (compilation excluded; the first-call compile time is reported
separately), best of 3, with 1 thread and, where the tool has threads, 2.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from render import head_scene  # noqa: E402

T_MIN, A_MIN, A_MAX = 1e-4, 1.0 / 255.0, 0.99


def inputs():
    from voxeltto.render import cpu_kernels as k
    from voxeltto.render import cpu_project as p

    gs, cam = head_scene(300000, "cpu")
    np_ = lambda t: t.detach().contiguous().numpy()  # noqa: E731
    rows, boxes = p.prepare_r(np_(gs.means), np_(gs.quats), np_(gs.scales), np_(gs.opacities),
                                 np_(gs.sh), 2, np_(cam.w2c[0]).astype(np.float64),
                                 np_(cam.K[0]).astype(np.float64), 0.01, 1e10, 224, 224)
    offsets, gids = k.bin_tiles(boxes, np.argsort(rows[:, 10], kind="stable"), 224, 224, 16)
    return rows, boxes, offsets, gids


def numba_kernel():
    from numba import njit, prange

    @njit(parallel=True, error_model="numpy", cache=False)
    def run(rows, boxes, offsets, gids, W, H, tiles_x, out):
        for t in prange(len(offsets) - 1):
            ox, oy = (t % tiles_x) * 16, (t // tiles_x) * 16
            for p in range(256):
                x, y = ox + p % 16, oy + p // 16
                if x >= W or y >= H:
                    continue
                px, py = x + 0.5, y + 0.5
                tr, r, g_, b, d = 1.0, 0.0, 0.0, 0.0, 0.0
                for e in range(offsets[t], offsets[t + 1]):
                    g = gids[e]
                    if x < boxes[g, 0] or x > boxes[g, 1] or y < boxes[g, 2] or y > boxes[g, 3]:
                        continue
                    dx, dy = px - rows[g, 0], py - rows[g, 1]
                    pw = -0.5 * (rows[g, 2] * dx * dx + rows[g, 4] * dy * dy) - rows[g, 3] * dx * dy
                    if pw > 0.0 or pw < rows[g, 6]:
                        continue
                    a = min(rows[g, 5] * math.exp(pw), A_MAX)
                    if a < A_MIN:
                        continue
                    nxt = tr * (1.0 - a)
                    if nxt < T_MIN:
                        break
                    w = a * tr
                    r += w * rows[g, 7]
                    g_ += w * rows[g, 8]
                    b += w * rows[g, 9]
                    d += w * rows[g, 10]
                    tr = nxt
                i = y * W + x
                out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4] = r, g_, b, math.log(tr), d

    return run


CPP = r"""
#include <torch/extension.h>
#include <cmath>
#include <algorithm>
void run(torch::Tensor rows_t, torch::Tensor boxes_t, torch::Tensor off_t, torch::Tensor gids_t,
         int64_t W, int64_t H, int64_t tiles_x, torch::Tensor out_t) {
  const double* rows = rows_t.data_ptr<double>(); const int64_t* boxes = boxes_t.data_ptr<int64_t>();
  const int64_t* off = off_t.data_ptr<int64_t>(); const int64_t* gids = gids_t.data_ptr<int64_t>();
  double* out = out_t.data_ptr<double>(); const int64_t nt = off_t.size(0) - 1; const int C = 11;
  #pragma omp parallel for schedule(dynamic, 1)
  for (int64_t t = 0; t < nt; ++t) {
    const int64_t ox = (t % tiles_x) * 16, oy = (t / tiles_x) * 16;
    for (int p = 0; p < 256; ++p) {
      const int64_t x = ox + p % 16, y = oy + p / 16;
      if (x >= W || y >= H) continue;
      const double px = x + 0.5, py = y + 0.5;
      double tr = 1.0, r = 0, g_ = 0, b = 0, d = 0;
      for (int64_t e = off[t]; e < off[t + 1]; ++e) {
        const int64_t g = gids[e]; const int64_t* bx = boxes + 4 * g;
        if (x < bx[0] || x > bx[1] || y < bx[2] || y > bx[3]) continue;
        const double* q = rows + C * g;
        const double dx = px - q[0], dy = py - q[1];
        const double pw = -0.5 * (q[2] * dx * dx + q[4] * dy * dy) - q[3] * dx * dy;
        if (pw > 0.0 || pw < q[6]) continue;
        const double a = std::min(q[5] * std::exp(pw), 0.99);
        if (a < 1.0 / 255.0) continue;
        const double nxt = tr * (1.0 - a);
        if (nxt < 1e-4) break;
        const double w = a * tr;
        r += w * q[7]; g_ += w * q[8]; b += w * q[9]; d += w * q[10]; tr = nxt;
      }
      double* o = out + 5 * (y * W + x);
      o[0] = r; o[1] = g_; o[2] = b; o[3] = std::log(tr); o[4] = d;
    }
  }
}
"""


def cpp_kernel():
    from torch.utils.cpp_extension import load_inline

    mod = load_inline("rtool", cpp_sources=CPP, functions=["run"],
                      extra_cflags=["-O3", "-march=native", "-fopenmp"], extra_ldflags=["-fopenmp"],
                      verbose=False)
    return mod.run


def warp_kernel():
    import warp as wp

    wp.config.quiet = True
    wp.init()

    @wp.kernel
    def run(rows: wp.array2d(dtype=wp.float64), boxes: wp.array2d(dtype=wp.int64),
            offsets: wp.array(dtype=wp.int64), gids: wp.array(dtype=wp.int64), W: wp.int64, H: wp.int64,
            tiles_x: wp.int64, out: wp.array2d(dtype=wp.float64)):
        i = wp.tid()
        x = wp.int64(i) % W
        y = wp.int64(i) // W
        t = (y // wp.int64(16)) * tiles_x + x // wp.int64(16)
        px = wp.float64(x) + wp.float64(0.5)
        py = wp.float64(y) + wp.float64(0.5)
        tr = wp.float64(1.0)
        r = wp.float64(0.0)
        g_ = wp.float64(0.0)
        b = wp.float64(0.0)
        d = wp.float64(0.0)
        for e in range(wp.int32(offsets[t]), wp.int32(offsets[t + wp.int64(1)])):
            g = gids[e]
            if x < boxes[g, 0] or x > boxes[g, 1] or y < boxes[g, 2] or y > boxes[g, 3]:
                continue
            dx = px - rows[g, 0]
            dy = py - rows[g, 1]
            pw = wp.float64(-0.5) * (rows[g, 2] * dx * dx + rows[g, 4] * dy * dy) - rows[g, 3] * dx * dy
            if pw > wp.float64(0.0) or pw < rows[g, 6]:
                continue
            a = wp.min(rows[g, 5] * wp.exp(pw), wp.float64(0.99))
            if a < wp.float64(1.0 / 255.0):
                continue
            nxt = tr * (wp.float64(1.0) - a)
            if nxt < wp.float64(1e-4):
                break
            w = a * tr
            r += w * rows[g, 7]
            g_ += w * rows[g, 8]
            b += w * rows[g, 9]
            d += w * rows[g, 10]
            tr = nxt
        out[i, 0] = r
        out[i, 1] = g_
        out[i, 2] = b
        out[i, 3] = wp.log(tr)
        out[i, 4] = d

    def call(rows, boxes, offsets, gids, W, H, tiles_x, out):
        arrs = [wp.array(rows, dtype=wp.float64, device="cpu"), wp.array(boxes, dtype=wp.int64, device="cpu"),
                wp.array(offsets, dtype=wp.int64, device="cpu"), wp.array(gids, dtype=wp.int64, device="cpu")]
        o = wp.zeros(out.shape, dtype=wp.float64, device="cpu")
        wp.launch(run, dim=W * H, inputs=[*arrs, W, H, tiles_x, o], device="cpu")
        wp.synchronize()
        out[:] = o.numpy()

    return call


def best(fn, rep=3):
    ts = []
    for _ in range(rep):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def main() -> None:
    import numba

    rows, boxes, offsets, gids = inputs()
    W = H = 224
    res = {}
    outs = {}
    tools = (("numba", numba_kernel), ("C++ (load_inline, OpenMP)", cpp_kernel), ("Warp", warp_kernel))
    for name, make in tools:
        try:
            t0 = time.perf_counter()
            fn = make()
            out = np.zeros((W * H, 5))
            args = (torch.from_numpy(rows), torch.from_numpy(boxes), torch.from_numpy(offsets),
                    torch.from_numpy(gids)) if name.startswith("C++") else (rows, boxes, offsets, gids)
            o_arg = torch.from_numpy(out) if name.startswith("C++") else out
            fn(*args, W, H, 14, o_arg)
            compile_s = time.perf_counter() - t0
        except Exception as exc:  # a tool that does not install or build here is reported, not fatal
            print(f"{name}: unavailable ({type(exc).__name__}: {exc})")
            continue
        times = {}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            numba.set_num_threads(threads)
            times[threads] = best(lambda fn=fn, args=args, o_arg=o_arg: fn(*args, W, H, 14, o_arg))
        res[name] = (compile_s, times)
        outs[name] = out.copy()
    ref = outs.get("numba")
    print("\n| tool | first call (compile) s | 1 thread ms | 2 threads ms | max |diff| vs numba |")
    print("|---|---|---|---|---|")
    for name, (c, t) in res.items():
        diff = float(np.abs(outs[name] - ref).max()) if ref is not None else float("nan")
        print(f"| {name} | {c:.1f} | {1000 * t[1]:.0f} | {1000 * t[2]:.0f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
