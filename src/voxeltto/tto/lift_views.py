"""The lift preparation of a long sequence with its per-view state on disk.

:func:`voxeltto.tto.prepare_lift_over` on :class:`~voxeltto.core.viewstack.ViewStack` s (depth,
confidence, images of N views on disk) instead of (N, ...) tensors: the same steps as
:func:`voxeltto.tto.loop.prepare_lift` in the windowed case (lift with the given cameras, the
windows' own depth-scale fits kept, per-view factors, photometric refinement, free-space filter),
each a pass over the views that reads one view and its partners at a time and writes its result
to a new stack beside the input, so memory does not grow with N. The numbers are those of the
tensor route (``tests/test_tto_lift_views.py`` compares them).
"""

from __future__ import annotations

import torch

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import Sim3
from voxeltto.core.viewstack import ViewStack
from voxeltto.head.lift import masked_depth

from .config import TTOConfig
from .scale import fit_view_scales

__all__ = ["prepare_lift_views", "head_depth_views"]


def prepare_lift_views(images, cameras: Cameras, predicted: Cameras, depth: ViewStack, conf, cfg: TTOConfig,
                       *, scale_fitted: dict, mask=None) -> dict:
    """(cameras, depth stack, keep stack or None, report) for the lift; arguments as
    :func:`voxeltto.tto.prepare_lift_over` with ``depth`` a stack (``images``, ``conf`` and
    ``mask`` a stack or a tensor, read per view)."""
    n = len(depth)
    if cfg.lift_cameras == "given":
        cams = Cameras(cameras.w2c.to(predicted.w2c), cameras.K.to(predicted.K), predicted.height,
                       predicted.width)
    else:
        cams = predicted
    cams = cams.to("cpu")
    if mask is not None:
        masked = depth.like("depth_masked")
        for i in range(n):
            masked[i] = masked_depth(depth[i], mask[i])
        depth = masked
    out: dict = {"cameras": cams, "scale_fit": None, "depth_refine": None, "free_space": None, "keep": None}
    if n < 2:
        out["depth"] = depth
        return out
    info = None
    if cfg.scale_fit != "none":
        info = dict(scale_fitted)
        if cfg.scale_per_view and info["used"]:
            wd = 0.0 if cfg.scale_fit == "rgb" else 1.0
            wr = 0.0 if cfg.scale_fit == "depth" else 1.0
            kv, vinfo = fit_view_scales(depth, cams, conf=conf, images=images, w_depth=wd, w_rgb=wr)
            scaled = depth.like("depth_scaled")
            for i in range(n):
                d = depth[i]
                scaled[i] = d * kv[i].to(d)
            depth = scaled
            info = {**info, "per_view": vinfo}
    out["scale_fit"] = info
    if cfg.depth_refine:
        from .refine import refine_depth

        depth, out["depth_refine"] = refine_depth(depth, cams, images, span=cfg.refine_span,
                                                  steps=cfg.refine_steps, window=cfg.refine_window,
                                                  smooth=cfg.refine_smooth, out=depth.like("depth_refined"))
    if cfg.free_space:
        from .refine import free_space_filter

        out["keep"], out["free_space"] = free_space_filter(depth, cams, tau=cfg.free_space_tau,
                                                           min_views=cfg.free_space_views,
                                                           out=depth.like("lift_mask", torch.bool))
    out["depth"] = depth
    return out


def head_depth_views(depth: ViewStack, keep: ViewStack | None, u2h: Sim3) -> ViewStack:
    """The lift depth in the head's frame (times ``u2h.s``), NaN outside ``keep``: a new stack."""
    head = depth.like("depth_head")
    for i in range(len(depth)):
        d = depth[i] if keep is None else masked_depth(depth[i], keep[i])
        head[i] = d * u2h.s
    return head
