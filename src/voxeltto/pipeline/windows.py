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
tiled when it exceeds ``max_voxels``, each tile decoded as soon as its U-Net run ends
(:func:`voxeltto.head.tiling.refine_decode_tiled`: only the decoded Gaussians of the whole grid
are held at once).

Frames.
* Unposed: window 0's predicted frame (its first view = identity, DA3's scale), as a single pass.
  Window k > 0 is brought into it by a Sim(3) fitted on the overlap: the overlap views' pixels
  back-projected with window k's depth and cameras (``src``) against the same pixels as already
  placed (``dst``, from the window that lifted those views), weighted by sqrt(conf_k conf_placed),
  every ``stride``-th pixel, by :func:`voxeltto.core.geometry.robust_sim3` (IRLS, Geman-McClure
  after a Huber warm-up: robust to gross per-pixel outliers such as depth edges and sky, not to an
  overlap that is wrong as a whole). ``x_chain = s R x_k + t``; cameras ``S.apply_w2c``, depth x s.
* Posed: each window runs TTO against its own given cameras (:func:`voxeltto.tto.run_tto`) and
  its window-wide depth-scale fit (its TTO alignment puts its depth on its own scale); the rest of
  the route's lift preparation (per-view scale factors, photometric refinement, free-space
  filter: :func:`voxeltto.tto.loop.prepare_lift`) then runs once over *all* views, as in a single
  pass, so views at window borders have partners across the border and the windows' scales are
  reconciled view by view. Then each window goes through the VFM once more with its adapters
  (kept on the CPU, a few MB) for the pixel features and is lifted. All windows share one head
  frame, the TTO normalisation of *all* given cameras (first camera = identity, unit mean centre
  distance), so the voxel size means the same thing as in a single pass. (Fitting everything per
  window left the windows' scales disagreeing: +1.8 AbsRel points against one pass; BENCHMARKS.md.)
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from voxeltto.core import Cameras, Sim3
from voxeltto.core.distributed import DistInfo, all_gather_object, gather_object
from voxeltto.core.errors import ConfigError, InputError
from voxeltto.core.geometry import backproject_depth, robust_sim3
from voxeltto.head.lift import lift_points, masked_depth
from voxeltto.head.normalize import gaussians_to_user
from voxeltto.head.tiling import refine_decode_tiled
from voxeltto.head.voxelize import VoxelAccumulator
from voxeltto.tto import run_tto
from voxeltto.tto.align import first_camera_frame
from voxeltto.tto.config import TTOConfig
from voxeltto.tto.loop import TTOResult, prepare_lift
from voxeltto.vfm.lora import disable_lora, enable_lora, get_adapters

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


@dataclass
class _Window:
    """One window's prediction, before it is placed: per view depth, conf and cameras on the CPU
    (what placing needs, shared between ranks), and on the rank that ran it what lifting needs
    (unposed: the device tensors; posed: the window's adapters)."""

    k: int
    w2c: Tensor  # (K, 4, 4) unposed: the window's own frame; posed: the adapted prediction, user frame
    K: Tensor  # (K, 3, 3)
    depth: Tensor  # (K, H, W)
    conf: Tensor  # (K, H, W)
    entry: dict[str, Any]  # the report's entry (views, tto, seconds)
    local: dict[str, Any] | None = None  # on the rank that ran it only

    def shared(self) -> _Window:
        return _Window(self.k, self.w2c, self.K, self.depth, self.conf, self.entry)


def _lift_views(acc: VoxelAccumulator, depth: Tensor, conf: Tensor, imgs: Tensor, feats: Tensor,
                cams: Cameras, vcfg) -> None:
    """Lift V views (all tensors with V leading) into ``acc``, ``vcfg.chunk_views`` at a time, as
    :func:`voxeltto.head.lift_and_voxelize` does."""
    with torch.no_grad():
        for a in range(0, len(depth), vcfg.chunk_views):
            c = slice(a, a + vcfg.chunk_views)
            acc.add(lift_points(depth[c], conf[c], imgs[c], feats[c], cams[c],
                                conf_percentile=vcfg.conf_percentile))


def _run_window(backend: VoxelTTOBackend, images: Tensor, idx: list[int], k: int, cameras: Cameras | None,
                steps: int, masks: Tensor | None = None) -> _Window:
    """The VFM (unposed) or TTO against the window's given cameras (posed) and the pixel features;
    ``masks`` (all N views): the window's masked-out pixels get no depth (not fitted, not lifted)."""
    model, dev = backend.model, backend.device
    t0 = time.perf_counter()
    H, W = images.shape[-2:]
    imgs = images[idx].to(dev)
    entry: dict[str, Any] = {"views": [idx[0], idx[-1]]}
    if cameras is None:
        with torch.no_grad():
            out, cams, depth, _ = model.run_vfm(imgs)
        conf = out.depth_conf[0]
        if masks is not None:
            depth = masked_depth(depth, masks[idx])
    else:  # TTO only: the depth is prepared for the lift over all views at once (_posed_lift)
        sub = Cameras(cameras.w2c[idx], cameras.K[idx], H, W).to(dev)
        res = run_tto(model.vfm, imgs, sub, cfg=_tto_only(backend.tto_config(steps, progress=False)),
                      mask=None if masks is None else masks[idx])
        entry["tto"] = {"steps": int(steps)}
        h = res.history
        if h:  # first and last step
            for key in ("loss", "rot_err_deg", "trans_err"):
                if key in h[0]:
                    entry["tto"][key] = [float(h[0][key]), float(h[-1][key])]
        adapters = None
        if res.adapters is not None:  # kept (CPU) for the lift pass; they must not shape the next window
            adapters = {k: v.detach().cpu().clone() for k, v in res.adapters.state_dict().items()}
            disable_lora(model.vfm)
        _, depth = res.lift_inputs()  # with the window's fitted depth scale
        if res.scale_fit is not None:
            entry["scale_fit"] = {k: v for k, v in res.scale_fit.items() if isinstance(v, bool | int | float)}
        cams = res.cameras_user
        entry["seconds"] = round(time.perf_counter() - t0, 4)
        return _Window(k, cams.w2c.detach().float().cpu(), cams.K.detach().float().cpu(),
                       depth.detach().float().cpu(), res.conf.detach().float().cpu(), entry,
                       {"adapters": adapters})
    with torch.no_grad():
        pixel_feats = model.head.feature_dpt([p[0] for p, _ in out.feats], imgs)
    del out  # the VFM's activations go here
    entry["seconds"] = round(time.perf_counter() - t0, 4)
    return _Window(k, cams.w2c.detach().float().cpu(), cams.K.detach().float().cpu(),
                   depth.detach().float().cpu(), conf.detach().float().cpu(), entry,
                   {"imgs": imgs, "feats": pixel_feats, "depth": depth.detach(), "conf": conf.detach(),
                    "cams": cams})


def _tto_only(cfg: TTOConfig) -> TTOConfig:
    """The route's TTO and its window-wide depth-scale fit (each window's TTO alignment puts its
    depth on its own scale), without the rest of the lift preparation (per-view factors,
    refinement, free-space filter), which runs over all views (:func:`_posed_lift`)."""
    return cfg.replace(scale_per_view=False, depth_refine=False, free_space=False)


def _posed_lift(images: Tensor, cameras: Cameras, depth: Tensor, conf: Tensor, w2c: Tensor, K: Tensor,
                cfg: TTOConfig, scale_fitted: dict, masks: Tensor | None = None) -> TTOResult:
    """The lift preparation of the route (:func:`voxeltto.tto.loop.prepare_lift`: given-camera
    lift, depth-scale fit, per-view factors, refinement, filter) over *all* N views at once, on the
    windows' TTO-adapted depth and cameras (user frame): the same fit a single pass makes, so the
    windows share one depth scale (fitted per window, the scales disagreed: BENCHMARKS.md)."""
    H, W = images.shape[-2:]
    res = TTOResult(output=None, cameras_user=Cameras(w2c, K, H, W), depth_user=depth, conf=conf,
                    pred_to_user=None, user_to_head=None, view_ids=list(range(len(depth))))
    return prepare_lift(res, images.float().cpu(), cameras.to("cpu"), cfg, scale_fitted=scale_fitted,
                        mask=None if masks is None else masks.cpu())


def predict_windows(backend: VoxelTTOBackend, images: Tensor, windows: list[list[int]],
                    cameras: Cameras | None = None, *, steps: int = 20, depth_refine: bool | None = None,
                    progress: bool = True, max_voxels: int | None = None, fit_stride: int = 4,
                    dist: DistInfo | None = None, masks: Tensor | None = None
                    ) -> tuple[Prediction | None, dict[str, Any]]:
    """Run the windows (module docstring) and decode the fused grid.

    images: (N, 3, H, W) in [0, 1]; windows: from :func:`plan_windows` (each view in at least one,
    every window after the first sharing views with an earlier one); cameras: the N given cameras
    (posed, user frame) or None. Returns the prediction (Gaussians, cameras, depth, conf of all N
    views; user frame when posed, window 0's frame when not) and the report for summary.json:
    {"windows": [{"views": [first, last], "lifted": n, "seconds": s, "fit" | "tto": {...}}], ...}.

    dist: the ``torchrun`` process group (:func:`voxeltto.core.distributed.init_distributed`;
    every rank calls this with the same inputs). The windows are run in rounds of one window per
    rank (window ``round * world + rank`` on this rank); after each round every rank receives every
    window's per-view depth, confidence and cameras (not its features), places the round's windows
    in order exactly as one process does (the same Sim(3) fits on the same numbers), and lifts its
    own window into its own accumulator. Rank 0 then merges the accumulators (order-independent:
    float64 sums) and decodes the grid; the other ranks return ``(None, report)``.
    """
    if not isinstance(backend, VoxelTTOBackend):
        raise ConfigError("windowed runs need the VoxelTTO model backend (voxeltto.pipeline.load_backend)")
    info = dist or DistInfo()
    model, dev = backend.model, backend.device
    n = images.shape[0]
    seen = sorted({i for w in windows for i in w})
    if seen != list(range(n)):
        raise InputError(f"the windows cover views {seen[:3]}..., not all {n}")
    for k in range(1, len(windows)):
        if not set(windows[k]) & {i for w in windows[:k] for i in w}:
            raise InputError(f"window {k} shares no view with the earlier ones; use an overlap >= 1")
    H, W = images.shape[-2:]
    depth_all = torch.zeros(n, H, W)
    conf_all = torch.zeros(n, H, W)
    w2c_all = torch.zeros(n, 4, 4)
    K_all = torch.zeros(n, 3, 3)
    placed = torch.zeros(n, dtype=torch.bool)
    vcfg = model.head.cfg.voxel
    acc: VoxelAccumulator | None = None  # its voxel size comes from window 0 (size_unit="footprint")
    u2h = None
    if cameras is not None:  # the TTO frame of all given cameras, computed as run_tto computes it
        _, _, g = first_camera_frame(cameras.w2c.detach().double())
        u2h = Sim3(g.s.float(), g.R.float(), g.t.float())
    report: list[dict[str, Any]] = []
    new_views: dict[int, list[int]] = {}  # posed: the views each window lifts
    mine_posed: list[_Window] = []  # posed: this rank's windows (their adapters) for the lift pass
    world = info.world_size
    for r0 in range(0, len(windows), world):
        mine = r0 + info.rank
        local = (_run_window(backend, images, windows[mine], mine, cameras, steps, masks)
                 if mine < len(windows) else None)
        shared = all_gather_object(local.shared() if local is not None else None, info)
        for win in shared:
            if win is None:
                continue
            k, idx = win.k, windows[win.k]
            new = [i for i in idx if not placed[i]]
            old = [i for i in idx if placed[i]]
            loc_new = [idx.index(i) for i in new]  # where this window's newly placed views sit in it
            entry = {**win.entry, "lifted": len(new)}
            sim = None
            if cameras is None and k > 0:  # window 0 is the frame: left exactly as predicted
                loc = [idx.index(i) for i in old]
                src, dst, weights = _overlap_pairs(win.depth[loc], win.conf[loc],
                                                   Cameras(win.w2c[loc], win.K[loc], H, W), depth_all[old],
                                                   conf_all[old], Cameras(w2c_all[old], K_all[old], H, W),
                                                   fit_stride)
                if len(src) < 3:
                    raise InputError(f"window {k}: the overlap views have no pixel with a valid depth in "
                                     "both windows; use a larger overlap", param="overlap")
                fit = robust_sim3(src.double(), dst.double(), weights.double())
                sim = Sim3(fit.sim.s.float(), fit.sim.R.float(), fit.sim.t.float())
                entry["fit"] = {**fit.summary(), "points": int(len(src))}
            w2c = win.w2c if sim is None else sim.apply_w2c(win.w2c)
            depth = win.depth if sim is None else win.depth * float(sim.s)
            if acc is None and cameras is None:
                first = Cameras(w2c, win.K, H, W).to(dev)[loc_new]
                acc = VoxelAccumulator(model.head.resolve_voxel_size(depth[loc_new].to(dev), first))
            if cameras is not None:
                new_views[k] = new
            elif local is not None and k == local.k:  # lift this rank's window into its accumulator
                loc_cams = local.local["cams"]
                lift_cams = Cameras(loc_cams.w2c.float() if sim is None else
                                    sim.to(loc_cams.w2c.device).apply_w2c(loc_cams.w2c.float()),
                                    loc_cams.K, H, W)
                d_lift = local.local["depth"] if sim is None else local.local["depth"] * float(sim.s)
                loc = local.local
                _lift_views(acc, d_lift[loc_new], loc["conf"][loc_new], loc["imgs"][loc_new],
                            loc["feats"][loc_new], lift_cams[loc_new], vcfg)
                local.local = None  # the window's activations go here
            depth_all[new] = depth[loc_new]
            conf_all[new] = win.conf[loc_new]
            w2c_all[new] = w2c[loc_new]
            K_all[new] = win.K[loc_new]  # posed: w2c_all holds the adapted prediction (pose errors)
            placed[new] = True
            report.append(entry)
            note = "" if "fit" not in entry else f", overlap residual {entry['fit']['median_residual']:.3g}"
            verb = "placed" if cameras is not None else "lifted"
            say(progress and info.is_main,
                f"window {k + 1}/{len(windows)}: views {idx[0]}..{idx[-1]}, {len(new)} {verb}{note}")
        if local is not None and cameras is not None:
            mine_posed.append(local)
        del local
    lift_report = None
    if cameras is not None:  # one lift preparation over all views, then each window lifted
        full = backend.tto_config(steps, progress=False, depth_refine=depth_refine)
        fits = [w.get("scale_fit") for w in report if w.get("scale_fit") is not None]
        scale_fitted = {"used": any(f["used"] for f in fits), "per_window": fits}
        lifted = _posed_lift(images, cameras, depth_all, conf_all, w2c_all, K_all, full, scale_fitted, masks)
        lift_report = {k: v for k, v in (("depth_scale_fit", lifted.scale_fit),
                                         ("depth_refine", lifted.depth_refine),
                                         ("free_space_filter", lifted.free_space)) if v is not None}
        head_cams, head_depth = lifted.head_inputs(user_to_head=u2h)
        first = windows[0]
        acc = VoxelAccumulator(model.head.resolve_voxel_size(head_depth[first].to(dev),
                                                             head_cams[first].to(dev)))
        adapters = get_adapters(model.vfm)
        say(progress and info.is_main, f"lift prepared over all {n} views; lifting the windows ...")
        for win in mine_posed:  # this rank's windows, again through the VFM with their adapters
            idx, new = windows[win.k], new_views[win.k]
            say(progress and info.is_main, f"window {win.k + 1}/{len(windows)}: {len(new)} views lifted")
            if not new:
                continue
            imgs = images[idx].to(dev)
            if win.local["adapters"] is not None:
                adapters.load_state_dict(win.local["adapters"])
                enable_lora(model.vfm)
            with torch.no_grad():
                out, _, _, _ = model.run_vfm(imgs)
                loc_new = [idx.index(i) for i in new]
                pixel_feats = model.head.feature_dpt([p[0] for p, _ in out.feats], imgs)[loc_new]
            _lift_views(acc, head_depth[new].to(dev), conf_all[new].to(dev), imgs[loc_new], pixel_feats,
                        head_cams[new].to(dev), vcfg)
            if win.local["adapters"] is not None:
                disable_lora(model.vfm)
            del out, pixel_feats, imgs
        pose_w2c, pose_K = w2c_all, K_all  # the adapted prediction, from the window that placed each view
        depth_all = head_depth.float()  # what was lifted (head frame), NaN where not lifted
        w2c_all, K_all = head_cams.w2c.float(), head_cams.K.float()  # the cameras it was lifted with
    assert acc is not None
    parts = gather_object(acc, info)
    info_out = {"windows": report, "window": len(windows[0]),
                "overlap": len(set(windows[0]) & set(windows[1])) if len(windows) > 1 else 0}
    if info.enabled:
        info_out["ranks"] = world
    if lift_report:
        info_out["lift"] = lift_report
    if parts is None:  # not rank 0: its share is with rank 0 now
        return None, info_out
    for other in parts[1:]:
        acc.merge(other)
    voxels = acc.result()
    if len(voxels) == 0:
        raise InputError("no valid pixels to lift (all depths non-finite or non-positive)")
    with torch.no_grad():
        decoded = refine_decode_tiled(model.head, voxels, max_voxels=max_voxels)
    head_cams = Cameras(w2c_all, K_all, H, W)
    if u2h is None:  # unposed: the head frame is window 0's frame, the output frame
        g, cams_out, depth_out = decoded.gaussians, head_cams, depth_all
        pose = cams_out
    else:
        g = gaussians_to_user(decoded.gaussians, u2h)
        inv = u2h.inverse()
        cams_out = Cameras(inv.apply_w2c(w2c_all.to(inv.R.dtype)).float(), K_all, H, W)
        depth_out = depth_all / float(u2h.s)
        pose = Cameras(pose_w2c, pose_K, H, W)
    pred = Prediction(g.detach(), cams_out, depth_out, conf_all, voxels=len(voxels), pose_cameras=pose,
                      gaussian_conf=voxels.conf[decoded.voxel].detach())
    info_out.update({"voxels": len(voxels), "tiled": max_voxels is not None and len(voxels) > max_voxels})
    return pred, info_out
