"""Compiled CPU path of both renderers: the numba kernels of :mod:`.cpu_kernels` under autograd.

The per-Gaussian work (sanitising, camera space, SH colour, EWA projection, boxes, tile lists) is
the reference's own torch code, so its gradients come from autograd as in the reference; only the
per-pixel work (the (pixel, Gaussian) pairs) is compiled. Each mode is one
``torch.autograd.Function`` whose backward recomputes the pairs (nothing per pair is saved) and
returns the gradients of the per-Gaussian inputs of the pixel stage:

R: means2d (N, 2), conic (N, 3), opacity (N,), colour (N, 3), camera z (N,);
V: whitening M (N, 3, 3), m0 = M mu (N, 3), opacity (N,), colour (N, 3).

The outputs are the reference's flat maps (same keys), so :func:`.api.render` assembles both the
same way. The V median is solved to convergence in float64 (the reference takes a fixed number of
Newton-bisection steps), so ``median_iters`` / ``median_newton`` do not apply here.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .project import ViewGaussians, ewa_project
from .tiles import TILE, box_r, box_v, tile_lists

__all__ = ["rasterize_r_cpu", "rasterize_v_cpu", "set_threads"]

try:  # the kernels compile on first use (cached on disk afterwards)
    import numba

    from . import cpu_kernels as _k
except Exception as exc:  # pragma: no cover - exercised when numba is missing or broken
    _k = None
    IMPORT_ERROR: Exception | None = exc
else:
    IMPORT_ERROR = None

AVAILABLE = _k is not None


def set_threads() -> int:
    """Use torch's thread count for the kernels (capped by numba's pool); returns the count used."""
    n = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    numba.set_parallel_chunksize(1)  # one tile per task: long tiles do not hold up a whole chunk
    return n


def _np(x: Tensor) -> np.ndarray:
    return x.detach().contiguous().cpu().numpy()


def _lists_np(boxes: tuple[Tensor, ...], order: Tensor, width: int, height: int):
    lists = tile_lists(boxes, order, width, height)
    box = torch.stack(boxes, -1).to(torch.int64)
    return _np(lists.offsets), _np(lists.gids), _np(box), lists.tiles_x


def _grads(buf: np.ndarray, gids: np.ndarray, n: int, like: Tensor) -> Tensor:
    out = _k.reduce_entries(buf, gids, n) if len(gids) else np.zeros((n, buf.shape[1]))
    return torch.from_numpy(out).to(like.dtype)


class _RasterR(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conic, opacity, color, z, lists, width, height):
        offsets, gids, box, tiles_x = lists
        set_threads()
        out = _k.r_forward(offsets, gids, box, _np(means2d), _np(conic), _np(opacity), _np(color), _np(z),
                           width, height, tiles_x, TILE)
        ctx.save_for_backward(means2d, conic, opacity, color, z)
        ctx.lists, ctx.size = lists, (width, height)
        return torch.from_numpy(out).to(means2d.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        means2d, conic, opacity, color, z = ctx.saved_tensors
        offsets, gids, box, tiles_x = ctx.lists
        width, height = ctx.size
        grad = np.ascontiguousarray(grad_out[:, :5].detach().cpu().numpy(), dtype=np.float64)
        buf = np.zeros((len(gids), _k.N_GRAD_R), dtype=_np(means2d).dtype)
        set_threads()
        _k.r_backward(offsets, gids, box, _np(means2d), _np(conic), _np(opacity), _np(color), _np(z), grad,
                      width, height, tiles_x, TILE, buf)
        g = _grads(buf, gids, len(opacity), means2d)
        return g[:, 0:2], g[:, 2:5], g[:, 5], g[:, 6:9], g[:, 9], None, None, None


class _RasterV(torch.autograd.Function):
    @staticmethod
    def forward(ctx, whiten, m0, opacity, color, lists, kvec, near, with_median, min_slope, width, height):
        offsets, gids, box, tiles_x = lists
        set_threads()
        out = _k.v_forward(offsets, gids, box, _np(whiten), _np(m0), _np(opacity), _np(color), kvec, near,
                           with_median, width, height, tiles_x, TILE)
        ctx.save_for_backward(whiten, m0, opacity, color)
        ctx.lists, ctx.kvec, ctx.size, ctx.min_slope = lists, kvec, (width, height), min_slope
        ctx.median = (np.ascontiguousarray(out[:, 6]), out[:, 7] > 0.5)
        return torch.from_numpy(out).to(whiten.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        whiten, m0, opacity, color = ctx.saved_tensors
        offsets, gids, box, tiles_x = ctx.lists
        width, height = ctx.size
        g_np = grad_out.detach().cpu().numpy()
        grad = np.ascontiguousarray(np.concatenate([g_np[:, :5], g_np[:, 6:7]], 1), dtype=np.float64)
        buf = np.zeros((len(gids), _k.N_GRAD_V), dtype=_np(whiten).dtype)
        set_threads()
        median_t, valid = ctx.median
        _k.v_backward(offsets, gids, box, _np(whiten), _np(m0), _np(opacity), _np(color), ctx.kvec, median_t,
                      valid, ctx.min_slope, grad, width, height, tiles_x, TILE, buf)
        g = _grads(buf, gids, len(opacity), whiten)
        return (g[:, 0:9].reshape(-1, 3, 3), g[:, 9:12], g[:, 12], g[:, 13:16],
                None, None, None, None, None, None, None)


def rasterize_r_cpu(vg: ViewGaussians, K: Tensor, width: int, height: int) -> dict[str, Tensor]:
    """R mode, compiled: the flat maps of :func:`.reference.rasterize_r`."""
    means2d, cov2d, conic = ewa_project(vg.mean_c, vg.cov_c, K, width, height)
    boxes = box_r(means2d, cov2d, vg.opacity, vg.keep, width, height)
    order = torch.sort(vg.mean_c[:, 2].detach(), stable=True).indices
    lists = _lists_np(boxes, order, width, height)
    out = _RasterR.apply(means2d, conic, vg.opacity, vg.color, vg.mean_c[:, 2], lists, width, height)
    return {"rgb": out[:, :3], "log_T": out[:, 3], "depth_expected": out[:, 4], "n_contrib": out[:, 5]}


def rasterize_v_cpu(vg: ViewGaussians, K: Tensor, width: int, height: int, near: float,
                    with_median: bool = True, min_slope: float = 1e-6) -> dict[str, Tensor]:
    """V mode, compiled: the flat maps of :func:`.reference.rasterize_v` (median to convergence)."""
    boxes = box_v(vg.mean_c, vg.cov_c, vg.opacity, vg.keep, K, width, height)
    order = torch.arange(len(vg.keep), device=vg.keep.device)
    lists = _lists_np(boxes, order, width, height)
    Kd = K.detach().to(torch.float64).cpu()
    kvec = np.array([Kd[0, 0], Kd[1, 1], Kd[0, 2], Kd[1, 2]], dtype=np.float64)
    out = _RasterV.apply(vg.whiten, vg.m0, vg.opacity, vg.color, lists, kvec, float(near), bool(with_median),
                         float(min_slope), width, height)
    return {"rgb": out[:, :3], "log_T": out[:, 3], "depth_expected": out[:, 4], "n_contrib": out[:, 5],
            "median_t": out[:, 6], "valid": out[:, 7] > 0.5}
