"""Compiled CPU path of both renderers: the numba kernels under one autograd function per view.

Forward, all compiled: the per-Gaussian stage (:mod:`.cpu_project`: sanitising, culling, camera
space, SH colour, EWA for R, conservative boxes, tile lists) and the per-pixel stage
(:mod:`.cpu_kernels`). Backward, all compiled: the pixel kernels' hand-written backward (V's from
the sorted pairs its forward kept, when they fit :data:`.cpu_kernels.v.SAVED_MAX_BYTES`) gives
the gradients of the packed per-Gaussian quantities the pixels read,

    R: means2d (N, 2), conic (N, 3), opacity (N,), colour (N, 3), camera z (N,);
    V: whitening M (N, 3, 3), m0 = M mu (N, 3), opacity (N,), colour (N, 3),

and the per-Gaussian stage's hand-written VJP (:func:`.cpu_project_vjp.vjp_r` / ``vjp_v``, held to
torch's autograd of :func:`.project.prepare_view` / :func:`.project.ewa_project` by the tests)
carries them to the Gaussians' parameters. When w2c or K require grad, the reference's own
per-Gaussian code is recomputed under autograd instead and one vector-Jacobian product gives the
parameters' and the camera's gradients.

The outputs are the reference's flat maps (same keys), so :func:`.api.render` assembles both the
same way. The V median is solved to convergence in float64 (the reference takes a fixed number of
Newton-bisection steps), or, with ``median_bisect`` > 0, by that many bisection steps and one
linear interpolation, the reference's ``median_newton=False``.
"""

from __future__ import annotations

import os
import sys
import time
import weakref

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from ..core.sh import sh_degree_of
from .project import ewa_project, prepare_view
from .tiles import TILE

__all__ = ["render_view_cpu", "set_threads", "AVAILABLE", "IMPORT_ERROR"]

try:  # the kernels compile on first use (cached on disk afterwards)
    import numba

    from . import cpu_kernels as _k
    from . import cpu_project as _p
    from . import cpu_project_vjp as _pv
except Exception as exc:  # pragma: no cover - exercised when numba is missing or broken
    _k = _p = _pv = None
    IMPORT_ERROR: Exception | None = exc
else:
    IMPORT_ERROR = None

AVAILABLE = _k is not None

# the first render of a process whose kernels are not in numba's disk cache compiles them (~35 s on
# 2 cores, once per install and numba version): say so rather than stall without a word
_COMPILE_NOTED = False


def _kernels() -> list:
    return [v for m in (_k, _p) for v in vars(m).values() if isinstance(v, numba.core.registry.CPUDispatcher)]


def uncached_kernels() -> list[str]:
    """Names of the compiled kernels whose first use in this process will compile them: those
    whose entry in numba's disk cache is stale, or all when the cache holds none of them (a new
    install). Helpers compiled only into other kernels never get an entry of their own and do not
    count. [] when the cache cannot be read."""
    stale, present = [], 0
    for d in _kernels():
        try:
            f = d._cache._cache_file
            if not os.path.exists(f._index_path):
                continue
            present += 1
            if not f._load_index():  # numba's index: {} when stale (source or numba changed)
                stale.append(d.__name__)
        except Exception:  # numba internals changed: say nothing rather than something wrong
            return []
    return stale if present else [d.__name__ for d in _kernels()]


def _say(msg: str) -> None:
    """A line on stderr that leaves a progress bar in place (tqdm's own writer)."""
    tqdm.write(msg, file=sys.stderr)
    sys.stderr.flush()


def _note_compile() -> float | None:
    """Once per process: if kernels must compile, say so (stderr) and return the start time."""
    global _COMPILE_NOTED
    if _COMPILE_NOTED:
        return None
    _COMPILE_NOTED = True
    missing = uncached_kernels()
    if not missing:
        return None
    _say(f"note: compiling the CPU render kernels ({len(missing)} not in numba's cache: once per install, "
         "about 50 s on 2 cores) ...")
    return time.perf_counter()


def set_threads() -> int:
    """Use torch's thread count for the kernels (capped by numba's pool); returns the count used.

    Starting numba's pool under its OpenMP layer resets the process's OpenMP thread count (the
    libgomp that torch uses too) to the pool size; torch's count is put back, so rendering never
    changes the threads of the user's other torch work."""
    want = torch.get_num_threads()
    n = max(1, min(want, numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    if torch.get_num_threads() != want:
        torch.set_num_threads(want)
    return n


def _tasks() -> int:
    return 8 * numba.get_num_threads()


def _np(x: Tensor) -> np.ndarray:
    return x.detach().contiguous().cpu().numpy()


def _nonempty(boxes: np.ndarray) -> np.ndarray:
    """The ids of the Gaussians with a non-empty box, in index order."""
    return np.flatnonzero((boxes[:, 1] >= boxes[:, 0]) & (boxes[:, 3] >= boxes[:, 2]))


_live_saved = [0]  # bytes of V's kept pairs alive in all views (their graphs not yet freed)


def _saved_layout(offsets, gids, boxes, cfg, tiles_x, dtype):
    """V's buffers for the sorted pairs (:func:`.cpu_kernels.v_saved_layout`) within what is left of
    SAVED_MAX_BYTES for all views together, or None (the backward then evaluates the pairs again)."""
    left = _k.v.SAVED_MAX_BYTES - _live_saved[0]
    saved = _k.v_saved_layout(offsets, gids, boxes, cfg.width, cfg.height, tiles_x, TILE, _tasks(),
                              np.float32 if dtype == torch.float32 else np.float64, left)
    if saved is not None:
        pairs = saved[0]
        _live_saved[0] += pairs.nbytes
        weakref.finalize(pairs, _release, pairs.nbytes)
    return saved


def _release(nbytes: int) -> None:
    _live_saved[0] -= nbytes


def _tile_order(boxes: np.ndarray, tiles_x: int) -> np.ndarray:
    """The ids of the Gaussians with a non-empty box, by the tile of their box's first pixel
    (row-major), ties by index."""
    key = ((boxes[:, 2] // TILE) * tiles_x + boxes[:, 0] // TILE).astype(np.float64)
    return _k.depth_order(_nonempty(boxes), key)


class _Config:
    """The non-tensor arguments of one view (passed to the autograd function as one object)."""

    def __init__(self, mode, width, height, near, far, degree, min_slope, with_median, bisect=0):
        self.mode, self.width, self.height = mode, width, height
        self.near, self.far, self.degree = near, far, degree
        self.min_slope, self.with_median, self.bisect = min_slope, with_median, bisect


class _RenderView(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, sh, w2c, K, cfg: _Config):
        set_threads()
        w2c_np = _np(w2c).astype(np.float64)
        k_np = _np(K).astype(np.float64)
        args = (_np(means), _np(quats), _np(scales), _np(opacities), _np(sh), cfg.degree, w2c_np, k_np,
                float(cfg.near), float(cfg.far), cfg.width, cfg.height)
        tiles_x = (cfg.width + TILE - 1) // TILE
        if cfg.mode == "R":
            rows, boxes = _p.prepare_r(*args)
            conics = None  # R tests each pair of its box directly (no silhouette spans)
        else:
            rows, boxes, conics = _p.prepare_v(*args)
        # the visible Gaussians' rows gathered into tile order: a tile's Gaussians then lie together in
        # memory (the pixel stage reads them per pair; on a scene in random order the pixel stage at
        # 224 px is 15 % (R) and 22 % (V) faster); ``order`` maps them back to the inputs
        order = _tile_order(boxes, tiles_x)
        rows, boxes = _k.gather_rows(order, rows, boxes)
        if cfg.mode == "R":
            depth = _k.depth_order(np.arange(len(order)), rows[:, 10])  # camera z of the means
            offsets, gids = _k.bin_tiles(boxes, depth, cfg.width, cfg.height, TILE)
            out, last = _k.r_forward(offsets, gids, boxes, rows, cfg.width, cfg.height, tiles_x, TILE,
                                     _tasks())
            kvec = None
        else:
            conics, = _k.gather_rows(order, conics)
            offsets, gids = _k.bin_tiles(boxes, np.arange(len(order)), cfg.width, cfg.height, TILE)
            kvec = np.array([k_np[0, 0], k_np[1, 1], k_np[0, 2], k_np[1, 2]])
            # with a backward to come, the forward keeps its sorted pairs (float32 for float32 inputs)
            saved = _saved_layout(offsets, gids, boxes, cfg, tiles_x, means.dtype) \
                if any(ctx.needs_input_grad[:7]) else None
            out = _k.v_forward(offsets, gids, boxes, conics, rows, kvec, float(cfg.near),
                               bool(cfg.with_median), cfg.width, cfg.height, tiles_x, TILE, _tasks(), saved,
                               cfg.bisect)
        if any(ctx.needs_input_grad[:7]):
            ctx.save_for_backward(means, quats, scales, opacities, sh, w2c, K)
            v = cfg.mode == "V"
            # what the pixel backward starts from: V the median's solution and validity (and the
            # forward's sorted pairs, or None), R the final log transmittance and each pixel's last
            # composited entry
            pixel = (out[:, 6].copy(), out[:, 7] > 0.5, saved) if v else (out[:, 3].copy(), last)
            ctx.state = (cfg, rows, boxes, conics, offsets, gids, kvec, pixel, order, args[:5], w2c_np, k_np)
        return torch.from_numpy(out).to(means.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        inputs = ctx.saved_tensors
        cfg, rows, boxes, conics, offsets, gids, kvec, pixel, order, params_np, w2c_np, k_np = ctx.state
        tiles_x = (cfg.width + TILE - 1) // TILE
        g = grad_out.detach().cpu().to(torch.float64).numpy()
        set_threads()
        if cfg.mode == "R":
            grad = np.ascontiguousarray(g[:, :5])
            buf = np.zeros((len(gids), _k.N_GRAD_R), dtype=np.float64)
            _k.r_backward(offsets, gids, boxes, rows, grad, *pixel, cfg.width, cfg.height, tiles_x, TILE,
                          buf, _tasks())
        else:
            grad = np.ascontiguousarray(np.concatenate([g[:, :5], g[:, 6:7]], 1))
            buf = np.zeros((len(gids), _k.N_GRAD_V), dtype=np.float64)
            median_t, valid, saved = pixel
            if saved is None:
                _k.v_backward(offsets, gids, boxes, conics, rows, kvec, median_t, valid, float(cfg.min_slope),
                              grad, cfg.width, cfg.height, tiles_x, TILE, buf, _tasks())
            else:
                pairs, _, pix_start, pix_count = saved
                _k.v_backward_saved(offsets, gids, rows, kvec, pairs, pix_start, pix_count, median_t, valid,
                                    float(cfg.min_slope), grad, cfg.width, cfg.height, tiles_x, TILE, buf,
                                    _tasks())
        n = inputs[0].shape[0]
        red = _k.reduce_entries(buf, gids, order, n)  # the entries index the gathered rows
        if not (ctx.needs_input_grad[5] or ctx.needs_input_grad[6]):
            return _params_backward(cfg, params_np, w2c_np, k_np, red, ctx.needs_input_grad)
        red = torch.from_numpy(red).to(inputs[0].dtype)
        want = [i for i in range(7) if ctx.needs_input_grad[i]]
        with torch.enable_grad():
            ins = [t.detach().requires_grad_(i in want) for i, t in enumerate(inputs)]
            vg = prepare_view(*ins[:5], ins[5], near=cfg.near, far=cfg.far, sh_degree=cfg.degree)
            if cfg.mode == "R":
                means2d, _, conic = ewa_project(vg.mean_c, vg.cov_c, ins[6], cfg.width, cfg.height)
                outs = [means2d, conic, vg.opacity, vg.color, vg.mean_c[:, 2]]
                gouts = [red[:, 0:2], red[:, 2:5], red[:, 5], red[:, 6:9], red[:, 9]]
            else:
                outs = [vg.whiten, vg.m0, vg.opacity, vg.color]
                gouts = [red[:, 0:9].reshape(-1, 3, 3), red[:, 9:12], red[:, 12], red[:, 13:16]]
            pairs = [(o, go) for o, go in zip(outs, gouts) if o.requires_grad]
            got = () if not pairs else torch.autograd.grad(
                [o for o, _ in pairs], [ins[i] for i in want], grad_outputs=[go for _, go in pairs],
                allow_unused=True)
        res: list[Tensor | None] = [None] * 8
        for i, gr in zip(want, got):
            res[i] = gr if gr is not None else torch.zeros_like(inputs[i])
        return tuple(res)


def _params_backward(cfg: _Config, params_np: tuple, w2c_np: np.ndarray, k_np: np.ndarray, red: np.ndarray,
                     needs) -> tuple:
    """The parameters' gradients from the packed rows' (compiled per-Gaussian VJP, camera fixed), on
    the forward's numpy views of the parameters."""
    if cfg.mode == "R":
        got = _pv.vjp_r(*params_np, cfg.degree, w2c_np, k_np, cfg.width, cfg.height, red)
    else:
        got = _pv.vjp_v(*params_np, cfg.degree, w2c_np, red)
    res: list[Tensor | None] = [None] * 8
    for i in range(5):
        if needs[i]:
            res[i] = torch.from_numpy(got[i])
    return tuple(res)


def render_view_cpu(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
                    w2c: Tensor, K: Tensor, width: int, height: int, *, mode: str, near: float, far: float,
                    sh_degree: int | None, min_slope: float = 1e-6,
                    with_median: bool = True, median_bisect: int = 0) -> dict[str, Tensor]:
    """One view through the compiled kernels: the flat maps of :func:`.reference.rasterize_r` /
    :func:`.reference.rasterize_v` (rgb without background, log_T, depth_expected, n_contrib; V also
    median_t and valid). Differentiable in every tensor argument. ``median_bisect`` > 0: the V
    median by that many bisection steps and one interpolation (0: Newton-bisection to convergence)."""
    if median_bisect < 0:
        raise ValueError(f"median_bisect must be >= 0, got {median_bisect}")
    stored = sh_degree_of(sh.shape[-2])
    degree = stored if sh_degree is None else int(sh_degree)
    if degree > stored:
        raise ValueError(f"asked for SH degree {degree} but only {stored} is stored")
    cfg = _Config(mode, int(width), int(height), float(near), float(far), degree, float(min_slope),
                  bool(with_median), int(median_bisect))
    t0 = _note_compile()
    out = _RenderView.apply(means, quats, scales, opacities, sh, w2c, K, cfg)
    if t0 is not None:
        _say(f"note: compiled the CPU render kernels in {time.perf_counter() - t0:.0f} s (cached for the "
             "next runs)")
    maps = {"rgb": out[:, :3], "log_T": out[:, 3], "depth_expected": out[:, 4], "n_contrib": out[:, 5]}
    if mode == "V":
        maps["median_t"] = out[:, 6]
        maps["valid"] = out[:, 7] > 0.5
    return maps
