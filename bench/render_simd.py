"""Can numba's loop vectorizer make R's pixel stage several times faster? One experiment, measured.

    .venv/bin/python bench/render_simd.py [--res 224 518]

R's forward pixel stage on the head-like scene of ``bench/render.py --head`` (300 k Gaussians), two
ways on the same packed rows, boxes and depth-ordered tile lists (the project's own per-Gaussian
stage and binning), 1 thread each, best of 4 after a warm-up:

- ``scalar f64``: the project's kernel (:func:`voxeltto.render.cpu_kernels.r_forward`): each
  Gaussian of a tile's list visits the pixels of its box with branches (skip, terminate), float64;
- ``simd f32``: a float32 kernel written for LLVM's loop vectorizer, which numba leaves on (its SLP
  vectorizer is off, so fixed-length or fully unrolled loops stay scalar). Per Gaussian one loop
  over the full 16-pixel tile rows of its box (``n_rows * 16`` lanes, 8 per AVX2 vector), every
  lane evaluated (a degree-6 polynomial exp, raised to the 32nd power) and masked arithmetically.
  What it took to get LLVM to vectorise the loop at all: unsigned loop indices (numba's negative-
  index wrap-around makes a signed index "indirect"), one flat state array (so that the distances
  between its fields are compile-time constants, no runtime alias checks), float counters (numba
  widens int32 arithmetic to int64, which halves the vector width), and masks multiplied in rather
  than selected (a select that keeps the old value becomes a conditional store, which runs scalar).
  The lanes are latency-bound (about 4.4 ns each here: the exp's 12-step dependency chain, no
  interleaving), and there are 2.4-1.8x more lanes than box pixels and 5-3x more than the pairs
  the scalar kernel evaluates an exp for.

Printed: times, the speed-up of the float32 kernel over the project's, lanes and box pixels, and the
largest difference of the outputs (float32 against float64 rounding).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np
import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import median_time  # noqa: E402
from render import head_camera, head_scene  # noqa: E402

FM = {"reassoc", "contract", "nsz", "arcp", "nnan", "ninf"}


def simd_kernel():
    from numba import njit

    f32 = np.float32
    t_min, a_max, a_min = f32(1e-4), f32(0.99), f32(1.0 / 255.0)
    one, half = f32(1.0), f32(0.5)
    u = np.uint64

    @njit(fastmath=FM, inline="always")
    def exp32(p):  # exp(p), p in [-8, 0]: the degree-6 Taylor polynomial of exp(p / 32), ^32
        y = p * f32(1.0 / 32.0)
        q = f32(1.0 / 720.0)
        q = q * y + f32(1.0 / 120.0)
        q = q * y + f32(1.0 / 24.0)
        q = q * y + f32(1.0 / 6.0)
        q = q * y + half
        q = q * y + one
        q = q * y + one
        q = q * q
        q = q * q
        q = q * q
        q = q * q
        return q * q

    @njit(fastmath=FM, error_model="numpy", inline="always")
    def box_rows(q0, q1, mx, my, fx0, fx1, ca, cb, cc, o, lvl, c0, c1, c2, c3, ef, st, px, py):
        """Composite one Gaussian into lanes q0..q1 of the tile state st (7 fields of 256); returns
        the number of pixels it finished."""
        kill = f32(0.0)
        for p in range(u(q0), u(q1)):
            T = st[p]
            fx = px[p]
            dx = fx - mx
            dy = py[p] - my
            power = -half * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
            a = min(o * exp32(min(max(power, f32(-8.0)), f32(0.0))), a_max)
            ok = ((T >= f32(0.0)) & (power <= f32(0.0)) & (power >= lvl) & (a >= a_min)
                  & (fx >= fx0) & (fx <= fx1))
            nxt = T * (one - a)
            dead = f32(ok & (nxt < t_min))
            live = f32(ok & (nxt >= t_min))
            wt = a * T * live
            st[p + u(256)] += wt * c0
            st[p + u(512)] += wt * c1
            st[p + u(768)] += wt * c2
            st[p + u(1024)] += wt * c3
            st[p] = T * (one - a * live) * (one - f32(2.0) * dead)
            st[p + u(1280)] += live
            lst = st[p + u(1536)]
            st[p + u(1536)] = lst + (ef - lst) * live
            kill += dead
        return kill

    @njit(fastmath=FM, error_model="numpy")
    def run(offsets, gids, boxes, rows, width, height, tiles_x):
        out = np.zeros((width * height, 6))
        st2 = np.empty((7, 256), np.float32)
        st = st2.reshape(-1)
        px = (np.arange(256) % 16).astype(np.float32) + half
        py = (np.arange(256) // 16).astype(np.float32) + half
        lanes = area = 0
        for t in range(len(offsets) - 1):
            e0, e1 = offsets[t], offsets[t + 1]
            if e1 == e0:
                continue
            ox, oy = (t % tiles_x) * 16, (t // tiles_x) * 16
            xe, ye = min(ox + 16, width) - 1, min(oy + 16, height) - 1
            st2[0] = 1.0
            st2[1:6] = 0.0
            st2[6] = -1.0
            alive = (xe - ox + 1) * (ye - oy + 1)
            for e in range(e0, e1):
                g = gids[e]
                x0, x1 = max(boxes[g, 0], ox) - ox, min(boxes[g, 1], xe) - ox
                y0, y1 = max(boxes[g, 2], oy) - oy, min(boxes[g, 3], ye) - oy
                q0, q1 = y0 * 16 + (x0 & ~7), y1 * 16 + ((x1 | 7) + 1)
                lanes += q1 - q0
                area += (x1 - x0 + 1) * (y1 - y0 + 1)
                r = rows[g]
                alive -= int(box_rows(q0, q1, r[0] - f32(ox), r[1] - f32(oy), f32(x0) + half, f32(x1) + half,
                                      r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10], f32(e - e0), st,
                                      px, py))
                if alive == 0:
                    break
            for y in range(oy, ye + 1):
                for x in range(ox, xe + 1):
                    p = (y - oy) * 16 + (x - ox)
                    i = y * width + x
                    out[i, 0], out[i, 1], out[i, 2] = st2[1, p], st2[2, p], st2[3, p]
                    out[i, 3], out[i, 4], out[i, 5] = math.log(abs(st2[0, p])), st2[4, p], st2[5, p]
        return out, lanes / max(area, 1)

    return run


def one_resolution(run, gs, cam224, res: int) -> str:
    """The table row of one resolution."""
    from voxeltto.render import cpu
    from voxeltto.render import cpu_kernels as k
    from voxeltto.render import cpu_project as p
    from voxeltto.render.tiles import TILE

    cam = head_camera(cam224, res)
    np_ = lambda t: t.detach().contiguous().numpy()  # noqa: E731
    rows, boxes = p.prepare_r(np_(gs.means), np_(gs.quats), np_(gs.scales), np_(gs.opacities), np_(gs.sh),
                              2, np_(cam.w2c[0]).astype(np.float64), np_(cam.K[0]).astype(np.float64),
                              0.01, 1e10, res, res)
    order = k.depth_order(cpu._nonempty(boxes), rows[:, 10])
    offsets, gids = k.bin_tiles(boxes, order, res, res, TILE)
    tiles_x = (res + TILE - 1) // TILE
    rows32 = rows.astype(np.float32)
    ref, _ = k.r_forward(offsets, gids, boxes, rows, res, res, tiles_x, TILE, 8)
    got, lanes = run(offsets, gids, boxes, rows32, res, res, tiles_x)
    t_ref = median_time(lambda: k.r_forward(offsets, gids, boxes, rows, res, res, tiles_x, TILE, 8), 4, min)
    t_got = median_time(lambda: run(offsets, gids, boxes, rows32, res, res, tiles_x), 4, min)
    d_rgb = float(np.abs(got[:, :3] - ref[:, :3]).max())
    d_dep = float(np.abs(got[:, 4] - ref[:, 4]).max())
    n_diff = float((got[:, 5] != ref[:, 5]).mean())
    return (f"| {res} | {1e3 * t_ref:.0f} | {1e3 * t_got:.0f} | {t_ref / t_got:.2f}x | {lanes:.2f} "
            f"| {d_rgb:.1e}, {d_dep:.1e} | {100 * n_diff:.3f} % |")


def main() -> None:
    import numba

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--res", type=int, nargs="+", default=[224, 518])
    args = ap.parse_args()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    gs, cam224 = head_scene(300000, "cpu")
    run = simd_kernel()
    print("| res | scalar f64 ms | simd f32 ms | speed-up | lanes / box pixels | max |diff| rgb, depth "
          "| n differs |")
    print("|---|---|---|---|---|---|---|")
    for res in args.res:
        print(one_resolution(run, gs, cam224, res))


if __name__ == "__main__":
    main()
