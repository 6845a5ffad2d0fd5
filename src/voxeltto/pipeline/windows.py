"""Long sequences: the views in windows of K with O overlapping, fused into one voxel grid.

    windows = plan_windows(n, window=16, overlap=4)     # [[0..15], [12..27], ...]
    pred, report = predict_windows(backend, images, windows)              # unposed
    pred, report = predict_windows(backend, images, windows, cameras=cams)  # posed: TTO per window

One VFM pass sees only one window, so its global attention (quadratic in the tokens) is bounded by
K views, and a window's activations are freed once its pixels are lifted. Every view is lifted
exactly once, by the first window that holds it, into one streaming
:class:`~voxeltto.head.voxelize.VoxelAccumulator`: the fused grid holds the same points a single
pass over all views would lift with the same depths and cameras (the accumulator is
order-independent). The sparse U-Net and the decoder then run once on the fused grid, spatially
tiled when it exceeds ``max_voxels`` (:func:`voxeltto.head.tiling.refine_tiled`).

Frames.
* Unposed: window 0's predicted frame (its first view = identity, DA3's scale), as a single pass.
  Window k > 0 is brought into it by a Sim(3) fitted on the overlap: the overlap views' pixels
  back-projected with window k's depth and cameras (``src``) against the same pixels as already
  placed (``dst``, from the window that lifted those views), weighted by sqrt(conf_k conf_placed),
  every ``stride``-th pixel, by :func:`voxeltto.core.geometry.robust_sim3` (IRLS, Geman-McClure
  after a Huber warm-up: robust to gross per-pixel outliers such as depth edges and sky, not to an
  overlap that is wrong as a whole). ``x_chain = s R x_k + t``; cameras ``S.apply_w2c``, depth x s.
* Posed: each window runs TTO against its own given cameras (:func:`voxeltto.tto.run_tto`) and
  is lifted in the user's frame (the route's ``lift_cameras``); all windows share one head frame,
  the TTO normalisation of *all* given cameras (first camera = identity, unit mean centre
  distance), so the voxel size means the same thing as in a single pass.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch import Tensor

from voxeltto.core import Cameras, Sim3
from voxeltto.core.errors import ConfigError, InputError
from voxeltto.core.geometry import backproject_depth, robust_sim3
from voxeltto.head.lift import lift_points
from voxeltto.head.normalize import gaussians_to_user
from voxeltto.head.tiling import decode_chunked, refine_tiled
from voxeltto.head.voxelize import VoxelAccumulator
from voxeltto.tto import run_tto
from voxeltto.tto.align import first_camera_frame
from voxeltto.vfm.lora import disable_lora

from .backend import Prediction, VoxelTTOBackend, say

__all__ = ["DEFAULT_MAX_VOXELS", "DEFAULT_OVERLAP", "DEFAULT_WINDOW", "plan_windows", "predict_windows"]

DEFAULT_WINDOW = 32  # views per VFM pass when a run has more (reconstruct --window)
DEFAULT_OVERLAP = 8  # views shared by consecutive windows (DA3-Streaming's choice)
DEFAULT_MAX_VOXELS = 2_000_000  # the fused grid's U-Net runs in spatial tiles beyond this many voxels


def plan_windows(n: int, window: int, overlap: int) -> list[list[int]]:
    """Windows of ``window`` consecutive view indices, consecutive windows sharing ``overlap``;
    the last window ends at view n - 1 (it may share more). One window when n <= window."""
    if window < 2:
        raise ConfigError(f"window must be >= 2 views, got {window}", param="window")
    if not 1 <= overlap < window:
        raise ConfigError(f"overlap must be in 1..window-1 ({window - 1}), got {overlap}", param="overlap")
    if n <= window:
        return [list(range(n))]
    step = window - overlap
    starts = list(range(0, n - window, step)) + [n - window]
    return [list(range(s, s + window)) for s in starts]


def _overlap_pairs(d_src: Tensor, c_src: Tensor, cams_src: Cameras, d_dst: Tensor, c_dst: Tensor,
                   cams_dst: Cameras, stride: int) -> tuple[Tensor, Tensor, Tensor]:
    """Corresponding world points of the same overlap pixels under two predictions: (src (P, 3),
    dst (P, 3), weights (P,) = sqrt(conf_src conf_dst)), every ``stride``-th pixel that has a valid
    depth in both."""
    ok = (torch.isfinite(d_src) & (d_src > 0) & torch.isfinite(d_dst) & (d_dst > 0))[:, ::stride, ::stride]
    src = backproject_depth(d_src, cams_src.K.to(d_src), cams_src.w2c.to(d_src))[:, ::stride, ::stride][ok]
    dst = backproject_depth(d_dst, cams_dst.K.to(d_dst), cams_dst.w2c.to(d_dst))[:, ::stride, ::stride][ok]
    w = (c_src.clamp_min(0) * c_dst.clamp_min(0)).sqrt()[:, ::stride, ::stride][ok]
    return src, dst, w


def predict_windows(backend: VoxelTTOBackend, images: Tensor, windows: list[list[int]],
                    cameras: Cameras | None = None, *, steps: int = 20, depth_refine: bool | None = None,
                    progress: bool = True, max_voxels: int | None = None,
                    fit_stride: int = 4) -> tuple[Prediction, dict[str, Any]]:
    """Run the windows (module docstring) and decode the fused grid.

    images: (N, 3, H, W) in [0, 1]; windows: from :func:`plan_windows` (each view in at least one,
    every window after the first sharing views with an earlier one); cameras: the N given cameras
    (posed, user frame) or None. Returns the prediction (Gaussians, cameras, depth, conf of all N
    views; user frame when posed, window 0's frame when not) and the report for summary.json:
    {"windows": [{"views": [first, last], "lifted": n, "seconds": s, "fit" | "tto": {...}}], ...}.
    """
    if not isinstance(backend, VoxelTTOBackend):
        raise ConfigError("windowed runs need the VoxelTTO model backend (voxeltto.pipeline.load_backend)")
    model, dev = backend.model, backend.device
    n = images.shape[0]
    seen = sorted({i for w in windows for i in w})
    if seen != list(range(n)):
        raise InputError(f"the windows cover views {seen[:3]}..., not all {n}")
    H, W = images.shape[-2:]
    depth_all = torch.zeros(n, H, W)
    conf_all = torch.zeros(n, H, W)
    w2c_all = torch.zeros(n, 4, 4)
    K_all = torch.zeros(n, 3, 3)
    pose_w2c = torch.zeros(n, 4, 4)  # posed: the adapted prediction per view (pose errors)
    placed = torch.zeros(n, dtype=torch.bool)
    vcfg = model.head.cfg.voxel
    acc: VoxelAccumulator | None = None  # its voxel size comes from the first window (size_unit="footprint")
    u2h = None
    if cameras is not None:  # the TTO frame of all given cameras, computed as run_tto computes it
        _, _, g = first_camera_frame(cameras.w2c.detach().double())
        u2h = Sim3(g.s.float(), g.R.float(), g.t.float())
    report: list[dict[str, Any]] = []
    for k, idx in enumerate(windows):
        t0 = time.perf_counter()
        new = [i for i in idx if not placed[i]]
        old = [i for i in idx if placed[i]]
        if k > 0 and not old:
            raise InputError(f"window {k} shares no view with the earlier ones; use an overlap >= 1")
        imgs = images[idx].to(dev)
        loc_new = [idx.index(i) for i in new]  # where this window's newly placed views sit in it
        entry: dict[str, Any] = {"views": [idx[0], idx[-1]], "lifted": len(new)}
        if cameras is None:
            with torch.no_grad():
                out, cams, depth, _ = model.run_vfm(imgs)
            conf = out.depth_conf[0]
            if k > 0:
                loc = [idx.index(i) for i in old]
                src, dst, weights = _overlap_pairs(depth[loc].float().cpu(), conf[loc].float().cpu(),
                                                   cams[loc].to("cpu"), depth_all[old], conf_all[old],
                                                   Cameras(w2c_all[old], K_all[old], H, W), fit_stride)
                if len(src) < 3:
                    raise InputError(f"window {k}: the overlap views have no pixel with a valid depth in "
                                     "both windows; use a larger overlap", param="overlap")
                fit = robust_sim3(src.double(), dst.double(), weights.double())
                d = cams.device
                sim = Sim3(fit.sim.s.float().to(d), fit.sim.R.float().to(d), fit.sim.t.float().to(d))
                entry["fit"] = {**fit.summary(), "points": int(len(src))}
            if k > 0:  # window 0 is the frame: left exactly as predicted
                cams = Cameras(sim.apply_w2c(cams.w2c.float()), cams.K, H, W)
                depth = depth * float(sim.s)
            lift_cams = cams
            feats_vfm = [p[0] for p, _ in out.feats]
        else:
            cfg = backend.tto_config(steps, progress=False, depth_refine=depth_refine)
            sub = Cameras(cameras.w2c[idx], cameras.K[idx], H, W).to(dev)
            res = run_tto(model.vfm, imgs, sub, cfg=cfg)
            lift_cams, depth = res.head_inputs(user_to_head=u2h)
            conf = res.conf
            out = res.output
            feats_vfm = [p[0] for p, _ in out.feats]
            pose_w2c[new] = res.cameras_user.w2c[loc_new].float().cpu()  # from the window that lifts it
            h = res.history
            entry["tto"] = {"steps": int(steps)}
            if h:  # first and last step
                for key in ("loss", "rot_err_deg", "trans_err"):
                    if key in h[0]:
                        entry["tto"][key] = [float(h[0][key]), float(h[-1][key])]
        if acc is None:
            acc = VoxelAccumulator(model.head.resolve_voxel_size(depth[loc_new], lift_cams[loc_new]))
        with torch.no_grad():
            pixel_feats = model.head.feature_dpt(feats_vfm, imgs)
            for a in range(0, len(loc_new), vcfg.chunk_views):  # as lift_and_voxelize does
                c = loc_new[a:a + vcfg.chunk_views]
                acc.add(lift_points(depth[c], conf[c], imgs[c], pixel_feats[c], lift_cams[c],
                                    conf_percentile=vcfg.conf_percentile))
        if cameras is not None and res.adapters is not None:
            disable_lora(model.vfm)  # this window's adapters must not shape the next one
        depth_all[new] = depth[loc_new].detach().float().cpu()
        conf_all[new] = conf[loc_new].detach().float().cpu()
        w2c_all[new] = lift_cams.w2c[loc_new].detach().float().cpu()
        K_all[new] = lift_cams.K[loc_new].detach().float().cpu()
        placed[new] = True
        del out, pixel_feats, feats_vfm, imgs  # the window's activations go here
        entry["seconds"] = round(time.perf_counter() - t0, 4)
        report.append(entry)
        note = "" if "fit" not in entry else f", overlap residual {entry['fit']['median_residual']:.3g}"
        say(progress, f"window {k + 1}/{len(windows)}: views {idx[0]}..{idx[-1]}, {len(new)} lifted{note}")
    voxels = acc.result()
    if len(voxels) == 0:
        raise InputError("no valid pixels to lift (all depths non-finite or non-positive)")
    with torch.no_grad():
        feats = refine_tiled(model.head, voxels, max_voxels=max_voxels)
        decoded = decode_chunked(model.head.decoder, feats, voxels, max_voxels)
    head_cams = Cameras(w2c_all, K_all, H, W)
    if u2h is None:  # unposed: the head frame is window 0's frame, the output frame
        g, cams_out, depth_out = decoded.gaussians, head_cams, depth_all
        pose = cams_out
    else:
        g = gaussians_to_user(decoded.gaussians, u2h)
        inv = u2h.inverse()
        cams_out = Cameras(inv.apply_w2c(w2c_all.to(inv.R.dtype)).float(), K_all, H, W)
        depth_out = depth_all / float(u2h.s)
        pose = Cameras(pose_w2c, K_all, H, W)
    pred = Prediction(g.detach(), cams_out, depth_out, conf_all, voxels=len(voxels), pose_cameras=pose)
    info = {"windows": report, "window": len(windows[0]),
            "overlap": len(set(windows[0]) & set(windows[1])) if len(windows) > 1 else 0,
            "voxels": len(voxels), "tiled": max_voxels is not None and len(voxels) > max_voxels}
    return pred, info
