"""``render``: the one entry point of both renderers, for one or many views."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal, get_args

import torch
from torch import Tensor

from ..core.cameras import Cameras
from ..core.errors import VoxelTTOWarning
from ..core.gaussians import Gaussians
from . import cpu
from .project import prepare_view
from .reference import ReferenceOptions, rasterize_r, rasterize_v

__all__ = ["IMPLS", "RENDER_MODES", "RenderMode", "RenderOutput", "check_mode", "compiled_cpu_available",
           "render", "triton_available"]

IMPLS = ("auto", "torch", "numba", "triton")

# The two renderers, named once: "V" stochastic-solid volume rendering (median depth), "R" 3DGS
# rasterization. Every option, flag and config that picks a renderer uses this type.
RenderMode = Literal["V", "R"]
RENDER_MODES: tuple[str, ...] = get_args(RenderMode)


def check_mode(mode: str, what: str = "mode") -> str:
    """``mode`` when it names a renderer, else ValueError naming ``what`` (the caller's parameter)."""
    if mode not in RENDER_MODES:
        raise ValueError(f"{what} must be one of {', '.join(RENDER_MODES)} (V: stochastic-solid volume "
                         f"rendering, R: 3DGS rasterization), got {mode!r}")
    return mode


@dataclass
class RenderOutput:
    """Rendered maps of N views.

    rgb (N, 3, H, W) with background; alpha (N, H, W) = 1 - final transmittance of the compositing;
    depth (N, H, W) camera z: R = normalised expected depth, V = median depth (0 where invalid);
    depth_expected (N, H, W) un-normalised sum_i w_i z_i (R: z of the means, V: z of the per-pixel
    peak points); depth_expected_norm = depth_expected / max(alpha, 1e-10);
    n_contrib (N, H, W) long: Gaussians composited per pixel.
    V only (None in R): median_t (ray distance), median_z (camera z), valid (bool: T(inf) < 1/2 and
    T(t_near) > 1/2; median maps are 0 elsewhere). impl: the implementation that ran ("torch",
    "numba" or "triton"; for V under "triton" the colour comes from the reference).
    """

    rgb: Tensor
    alpha: Tensor
    depth: Tensor
    depth_expected: Tensor
    depth_expected_norm: Tensor
    n_contrib: Tensor
    mode: str
    median_t: Tensor | None = None
    median_z: Tensor | None = None
    valid: Tensor | None = None
    impl: str = "torch"


def triton_available() -> bool:
    """True when the Triton kernels can run (CUDA tensors, or TRITON_INTERPRET=1 on the CPU)."""
    try:
        from . import triton_r

        return triton_r.HAS_TRITON
    except Exception:  # pragma: no cover - import problems of an optional dependency
        return False


def compiled_cpu_available() -> bool:
    """True when the numba CPU kernels import (``impl="numba"``; what ``auto`` picks on the CPU)."""

    return cpu.AVAILABLE


_warned_fallback = False


def _resolve_impl(impl: str, device: torch.device) -> str:
    """The implementation ``impl`` means for tensors on ``device``."""
    global _warned_fallback
    if impl == "triton" and not triton_available():
        raise ValueError("impl='triton' needs the triton package (and CUDA or TRITON_INTERPRET=1)")
    if impl == "numba":
        if device.type != "cpu":
            raise ValueError(f"impl='numba' renders CPU tensors only, got {device.type} tensors")
        if not compiled_cpu_available():
            from . import cpu

            raise ValueError(f"impl='numba' needs numba (pip install numba): {cpu.IMPORT_ERROR}")
    if impl != "auto":
        return impl
    if device.type != "cpu":
        # the Triton kernels are tested under the interpreter only; "auto" stays on the reference on
        # CUDA until scripts/gpu_check.sh has passed on a GPU (ask for impl="triton" explicitly)
        return "torch"
    if compiled_cpu_available():
        return "numba"
    if not _warned_fallback:
        from . import cpu

        warnings.warn(f"voxeltto.render: the compiled CPU renderer is unavailable ({cpu.IMPORT_ERROR}); "
                      "using the much slower PyTorch reference. Install numba to fix this.",
                      VoxelTTOWarning, stacklevel=3)
        _warned_fallback = True
    return "torch"


def _check(gaussians: Gaussians, cameras: Cameras, mode: str, background, near: float, far: float,
           impl: str, median_iters: int | None, chunk_elems: int) -> None:
    if not isinstance(gaussians, Gaussians):
        raise ValueError(f"render expects a core.Gaussians, got {type(gaussians).__name__}")
    if not isinstance(cameras, Cameras):
        raise ValueError(f"render expects a core.Cameras, got {type(cameras).__name__}")
    check_mode(mode)
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {', '.join(map(repr, IMPLS))}, got {impl!r}")
    if not (0 < near < far):
        raise ValueError(f"need 0 < near < far, got near={near} far={far}")
    if median_iters is not None and int(median_iters) < 0:
        raise ValueError(f"median_iters must be >= 0, got {median_iters}")
    if int(chunk_elems) < 1:
        raise ValueError(f"chunk_elems must be positive, got {chunk_elems}")
    if background is not None and tuple(torch.as_tensor(background).shape) != (3,):
        raise ValueError(f"background must have shape (3,), got {tuple(torch.as_tensor(background).shape)}")


def render(gaussians: Gaussians, cameras: Cameras, *, mode: str = "V", background: Tensor | None = None,
           near: float = 0.01, far: float = 1e10, sh_degree: int | None = None, impl: str = "auto",
           median_iters: int | None = None, median_newton: bool = True, median_min_slope: float = 1e-6,
           chunk_elems: int = 1 << 20, checkpoint: bool = True) -> RenderOutput:
    """Render ``gaussians`` from every camera in ``cameras``.

    mode "R": classic 3DGS (EWA splats, 0.3 px^2 dilation, sorted by camera z of the mean).
    mode "V": stochastic solid with exact ray evaluation, per-pixel t* order, median depth.
    background: (3,) colour added as T_final * bg (default black). near/far cull on the camera z of
    each mean (V also starts its median search at the ray point with z = near).
    sh_degree: SH bands used (default: all stored). impl: "torch" (the reference, the definition),
    "numba" (compiled CPU kernels of both modes, forward and backward, :mod:`.cpu`; the median is
    solved to convergence in float64, or with ``median_newton=False`` by ``median_iters`` (default
    40) bisection steps and one interpolation, as the reference; ``chunk_elems``/``checkpoint`` do
    not apply), "triton" (fused kernels: CUDA, or the CPU under
    TRITON_INTERPRET=1; R fully, V for the median depth, by bisection with ``median_iters``
    (default 40) steps, its colour from the reference) or "auto": "numba" for CPU tensors (the
    reference, with one warning, when numba cannot be imported), the reference on CUDA (the Triton
    kernels are not yet validated on a GPU). ``RenderOutput.impl`` says which ran.
    median_iters: reference solver steps (default: one pass of 6 probes, then 8 Newton-bisection
    steps; or 40 bisection steps with ``median_newton=False``);
    median_min_slope clamps |d log T/dt| in the implicit gradient. chunk_elems bounds the
    (pixel, Gaussian) pairs the reference holds at once; checkpoint recomputes its chunks in backward.
    """
    _check(gaussians, cameras, mode, background, near, far, impl, median_iters, chunk_elems)
    dtype, dev = gaussians.dtype, gaussians.device
    cams = cameras.to(device=dev, dtype=dtype)
    H, W = cams.height, cams.width
    bg = torch.zeros(3, dtype=dtype, device=dev) if background is None else \
        torch.as_tensor(background, dtype=dtype, device=dev)
    opts = ReferenceOptions(chunk_elems=int(chunk_elems), median_iters=median_iters,
                            median_newton=median_newton, median_min_slope=median_min_slope,
                            checkpoint=checkpoint)
    impl = _resolve_impl(impl, dev)
    use_triton = impl == "triton"
    if impl == "numba":
        from .cpu import render_view_cpu
    views = []
    for i in range(len(cams)):
        if impl == "numba":
            g = gaussians
            bisect = 0 if median_newton else (40 if median_iters is None else int(median_iters))
            views.append(render_view_cpu(g.means, g.quats, g.scales, g.opacities, g.sh, cams.w2c[i],
                                         cams.K[i], W, H, mode=mode, near=near, far=far,
                                         sh_degree=sh_degree, min_slope=median_min_slope,
                                         median_bisect=bisect))
            continue
        vg = prepare_view(gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities,
                          gaussians.sh, cams.w2c[i], near=near, far=far, sh_degree=sh_degree)
        if mode == "R":
            if use_triton:
                from .triton_r import rasterize_r_triton

                views.append(rasterize_r_triton(vg, cams.K[i], W, H))
            else:
                views.append(rasterize_r(vg, cams.K[i], W, H, opts))
        elif use_triton:
            from .triton_v import median_v_triton

            maps = rasterize_v(vg, cams.K[i], W, H, near, opts, with_median=False)
            maps["median_t"], maps["valid"] = median_v_triton(
                vg, cams.K[i], W, H, near, iters=40 if median_iters is None else median_iters,
                min_slope=median_min_slope)
            views.append(maps)
        else:
            views.append(rasterize_v(vg, cams.K[i], W, H, near, opts))

    def stack(key: str) -> Tensor:
        return torch.stack([v[key] for v in views]).reshape(len(cams), H, W, *views[0][key].shape[1:])

    log_t = stack("log_T")
    t_final = torch.exp(log_t)
    alpha = 0.0 - torch.expm1(log_t)  # (not -expm1: keeps +0.0 where nothing is hit)
    rgb = stack("rgb") + t_final[..., None] * bg
    depth_exp = stack("depth_expected")
    depth_norm = depth_exp / alpha.clamp_min(1e-10)
    n = stack("n_contrib").round().long()
    out = RenderOutput(rgb=rgb.permute(0, 3, 1, 2), alpha=alpha, depth=depth_norm, depth_expected=depth_exp,
                       depth_expected_norm=depth_norm, n_contrib=n, mode=mode, impl=impl)
    if mode == "V":
        med_t = stack("median_t")
        valid = stack("valid")
        # camera z of the median point: t times the z component of the unit ray direction
        dirs = cams.camera_dirs()  # (N, H, W, 3)
        med_z = med_t * dirs[..., 2]
        out.median_t, out.median_z, out.valid, out.depth = med_t, med_z, valid, med_z
    return out
