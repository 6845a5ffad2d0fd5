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
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from voxeltto.core import Cameras, Sim3
from voxeltto.core.distributed import DistInfo, all_gather_object, gather_object
from voxeltto.core.errors import ConfigError, InputError
from voxeltto.core.geometry import backproject_depth
from voxeltto.core.sim3_fit import robust_sim3
from voxeltto.core.viewstack import ViewStack
from voxeltto.head.lift import lift_points, masked_depth
from voxeltto.head.normalize import gaussians_to_user
from voxeltto.head.out_of_core import SpilledGrid, decode_spilled
from voxeltto.head.tiling import refine_decode_tiled, unet_alignment, unet_halo
from voxeltto.head.voxelize import VoxelAccumulator
from voxeltto.tto import head_frame, prepare_lift_over, run_tto
from voxeltto.vfm.lora import disable_lora, enable_lora, get_adapters

from .backend import Prediction, VoxelTTOBackend, say

__all__ = ["DEFAULT_MAX_VOXELS", "DEFAULT_OVERLAP", "DEFAULT_WINDOW", "SPILL_MAX_VOXELS", "SPILL_TILE",
           "plan_windows", "predict_windows", "spill_tiling"]

DEFAULT_WINDOW = 32  # views per VFM pass when a run has more (reconstruct --window)
DEFAULT_OVERLAP = 8  # views shared by consecutive windows (DA3-Streaming's choice)
DEFAULT_MAX_VOXELS = 2_000_000  # the fused grid's U-Net runs in spatial tiles beyond this many voxels
SPILL_TILE = 64  # with a spill folder: the on-disk grid's buckets (U-Net tiles), voxels per side
SPILL_MAX_VOXELS = 150_000  # ... and the most voxels one U-Net run takes (denser buckets: sub-tiles)


def spill_tiling(unet) -> tuple[int, int]:
    """(tile size, halo) of the on-disk grid for this U-Net: SPILL_TILE rounded up to the U-Net's
    coarsest stride and to at least its halo (:mod:`voxeltto.head.tiling`)."""
    al = unet_alignment(unet)
    size = max(-(-SPILL_TILE // al), -(-unet_halo(unet) // al)) * al
    return size, unet_halo(unet, size)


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


def check_windows(windows: list[list[int]], n: int) -> None:
    """Refuse a window plan that misses a view or has a window sharing no view with the earlier
    ones (:class:`InputError`): every window after the first is placed by its overlap."""
    seen = sorted({i for w in windows for i in w})
    if seen != list(range(n)):
        raise InputError(f"the windows cover views {seen[:3]}..., not all {n}")
    for k in range(1, len(windows)):
        if not set(windows[k]) & {i for w in windows[:k] for i in w}:
            raise InputError(f"window {k} shares no view with the earlier ones; use an overlap >= 1")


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
                                conf_percentile=vcfg.conf_percentile, weighting=vcfg.weighting))


def _on_cpu(k: int, cams: Cameras, depth: Tensor, conf: Tensor, entry: dict[str, Any],
            local: dict[str, Any]) -> _Window:
    return _Window(k, cams.w2c.detach().float().cpu(), cams.K.detach().float().cpu(),
                   depth.detach().float().cpu(), conf.detach().float().cpu(), entry, local)


def _run_window(backend: VoxelTTOBackend, images: Tensor, idx: list[int], k: int, cameras: Cameras | None,
                steps: int, masks: Tensor | None = None) -> _Window:
    """The VFM (unposed) or TTO against the window's given cameras (posed) and the pixel features;
    ``masks`` (all N views): the window's masked-out pixels get no depth (not fitted, not lifted)."""
    if cameras is not None:
        return _run_posed_window(backend, images, idx, k, cameras, steps, masks)
    model, dev = backend.model, backend.device
    t0 = time.perf_counter()
    imgs = images[idx].to(dev)
    with torch.no_grad():
        out, cams, depth, _ = model.run_vfm(imgs)
        conf = out.depth_conf[0]
        if masks is not None:
            depth = masked_depth(depth, masks[idx])
        pixel_feats = model.head.feature_dpt([p[0] for p, _ in out.feats], imgs)
    del out  # the VFM's activations go here
    entry = {"views": [idx[0], idx[-1]], "seconds": round(time.perf_counter() - t0, 4)}
    return _on_cpu(k, cams, depth, conf, entry, {"imgs": imgs, "feats": pixel_feats, "depth": depth.detach(),
                                                 "conf": conf.detach(), "cams": cams})


def _run_posed_window(backend: VoxelTTOBackend, images: Tensor, idx: list[int], k: int, cameras: Cameras,
                      steps: int, masks: Tensor | None) -> _Window:
    """TTO only (``TTOConfig.window_only``): the depth is prepared for the lift over all views at
    once (:func:`voxeltto.tto.prepare_lift_over`); the window keeps its adapters (CPU) for the
    lift pass."""
    model, dev = backend.model, backend.device
    t0 = time.perf_counter()
    H, W = images.shape[-2:]
    sub = Cameras(cameras.w2c[idx], cameras.K[idx], H, W).to(dev)
    res = run_tto(model.vfm, images[idx].to(dev), sub,
                  cfg=backend.tto_config(steps, progress=False).window_only(),
                  mask=None if masks is None else masks[idx])
    entry: dict[str, Any] = {"views": [idx[0], idx[-1]], "tto": {"steps": int(steps)}}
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
    entry["seconds"] = round(time.perf_counter() - t0, 4)
    return _on_cpu(k, res.cameras_user, depth, res.conf, entry, {"adapters": adapters})


class _WindowRun:
    """The state of one :func:`predict_windows` call: the views placed so far (depth, conf and
    cameras of all N on the CPU), the accumulator, and the report. :meth:`place` takes the
    windows in order; posed runs then :meth:`lift_posed`; rank 0 :meth:`decode` s."""

    def __init__(self, backend: VoxelTTOBackend, images: Tensor, windows: list[list[int]],
                 cameras: Cameras | None, steps: int, masks: Tensor | None, fit_stride: int,
                 progress: bool, spill=None) -> None:
        self.backend, self.images, self.windows, self.cameras = backend, images, windows, cameras
        self.steps, self.masks, self.fit_stride, self.progress = steps, masks, fit_stride, progress
        n, _, self.H, self.W = images.shape
        self.spill = spill
        if spill is None:
            self.depth, self.conf = torch.zeros(n, self.H, self.W), torch.zeros(n, self.H, self.W)
        else:  # per-view state on disk (module doc)
            self.depth = ViewStack(spill, "depth_placed", n, (self.H, self.W))
            self.conf = ViewStack(spill, "conf", n, (self.H, self.W))
        self.w2c, self.K = torch.zeros(n, 4, 4), torch.zeros(n, 3, 3)
        self.placed = torch.zeros(n, dtype=torch.bool)
        self.acc: VoxelAccumulator | None = None  # unposed: its voxel size comes from window 0
        # posed: the head frame of all given cameras, as run_tto computes it for its own
        self.u2h = None if cameras is None else head_frame(cameras)
        self.report: list[dict[str, Any]] = []
        self.new_views: dict[int, list[int]] = {}  # posed: the views each window lifts
        self.posed_windows: list[_Window] = []  # posed: this rank's windows (their adapters)
        self.lift_report: dict[str, Any] | None = None
        self.pose: Cameras | None = None  # posed: the adapted prediction (pose errors)

    def _new_grid(self, voxel_size: float) -> VoxelAccumulator | SpilledGrid:
        if self.spill is None:
            return VoxelAccumulator(voxel_size)
        return SpilledGrid(self.spill / "grid", voxel_size, spill_tiling(self.backend.model.head.unet)[0])

    def predict(self, k: int) -> _Window:
        return _run_window(self.backend, self.images, self.windows[k], k, self.cameras, self.steps,
                           self.masks)

    def _fit_overlap(self, win: _Window, old: list[int]) -> tuple[Sim3, dict[str, Any]]:
        """The Sim(3) that brings window ``win`` onto the already placed views ``old``."""
        idx, H, W = self.windows[win.k], self.H, self.W
        loc = [idx.index(i) for i in old]
        src, dst, weights = _overlap_pairs(win.depth[loc], win.conf[loc],
                                           Cameras(win.w2c[loc], win.K[loc], H, W), self.depth[old],
                                           self.conf[old], Cameras(self.w2c[old], self.K[old], H, W),
                                           self.fit_stride)
        if len(src) < 3:
            raise InputError(f"window {win.k}: the overlap views have no pixel with a valid depth in both "
                             "windows; use a larger overlap", param="overlap")
        fit = robust_sim3(src.double(), dst.double(), weights.double())
        return Sim3(fit.sim.s.float(), fit.sim.R.float(), fit.sim.t.float()), {**fit.summary(),
                                                                               "points": int(len(src))}

    def place(self, win: _Window, local: _Window | None) -> None:
        """Place window ``win`` (unposed: by its overlap, window 0 as predicted), record its newly
        placed views and, unposed on the rank that ran it (``local``), lift them."""
        k, idx = win.k, self.windows[win.k]
        new = [i for i in idx if not self.placed[i]]
        old = [i for i in idx if self.placed[i]]
        loc_new = [idx.index(i) for i in new]  # where this window's newly placed views sit in it
        entry = {**win.entry, "lifted": len(new)}
        sim = None
        if self.cameras is None and k > 0:  # window 0 is the frame: left exactly as predicted
            sim, entry["fit"] = self._fit_overlap(win, old)
        w2c = win.w2c if sim is None else sim.apply_w2c(win.w2c)
        depth = win.depth if sim is None else win.depth * float(sim.s)
        if self.acc is None and self.cameras is None:
            first = Cameras(w2c, win.K, self.H, self.W).to(self.backend.device)[loc_new]
            self.acc = self._new_grid(self.backend.model.head.resolve_voxel_size(
                depth[loc_new].to(self.backend.device), first))
        if self.cameras is not None:
            self.new_views[k] = new
        elif local is not None and k == local.k:  # lift this rank's window into its accumulator
            self._lift_unposed(local, sim, loc_new)
        self.depth[new], self.conf[new] = depth[loc_new], win.conf[loc_new]
        self.w2c[new], self.K[new] = w2c[loc_new], win.K[loc_new]
        self.placed[new] = True
        self.report.append(entry)
        note = "" if "fit" not in entry else f", overlap residual {entry['fit']['median_residual']:.3g}"
        verb = "placed" if self.cameras is not None else "lifted"
        say(self.progress, f"window {k + 1}/{len(self.windows)}: views {idx[0]}..{idx[-1]}, {len(new)} "
                           f"{verb}{note}")

    def _lift_unposed(self, local: _Window, sim: Sim3 | None, loc_new: list[int]) -> None:
        loc = local.local
        cams = loc["cams"]
        w2c = cams.w2c.float() if sim is None else sim.to(cams.w2c.device).apply_w2c(cams.w2c.float())
        depth = loc["depth"] if sim is None else loc["depth"] * float(sim.s)
        _lift_views(self.acc, depth[loc_new], loc["conf"][loc_new], loc["imgs"][loc_new],
                    loc["feats"][loc_new], Cameras(w2c, cams.K, self.H, self.W)[loc_new],
                    self.backend.model.head.cfg.voxel)
        local.local = None  # the window's activations go here

    def lift_posed(self, depth_refine: bool | None) -> None:
        """One lift preparation over all views (:func:`voxeltto.tto.prepare_lift_over`), then each
        of this rank's windows through the VFM again with its adapters, its new views lifted."""
        backend, n = self.backend, len(self.placed)
        fits = [w.get("scale_fit") for w in self.report if w.get("scale_fit") is not None]
        lifted = prepare_lift_over(self.images, self.cameras, Cameras(self.w2c, self.K, self.H, self.W),
                                   self.depth, self.conf,
                                   backend.tto_config(self.steps, progress=False, depth_refine=depth_refine),
                                   scale_fitted={"used": any(f["used"] for f in fits), "per_window": fits},
                                   mask=self.masks)
        self.lift_report = {k: v for k, v in (("depth_scale_fit", lifted.scale_fit),
                                              ("depth_refine", lifted.depth_refine),
                                              ("free_space_filter", lifted.free_space)) if v is not None}
        head_cams, head_depth = lifted.head_inputs(user_to_head=self.u2h)
        first, dev = self.windows[0], backend.device
        self.acc = self._new_grid(backend.model.head.resolve_voxel_size(head_depth[first].to(dev),
                                                                        head_cams[first].to(dev),
                                                                        user_scale=float(self.u2h.s)))
        say(self.progress, f"lift prepared over all {n} views; lifting the windows ...")
        for win in self.posed_windows:
            self._lift_posed_window(win, head_cams, head_depth)
        self.pose = Cameras(self.w2c, self.K, self.H, self.W)  # from the window that placed each view
        # what was lifted (head frame), NaN where not lifted
        self.depth = head_depth.float() if isinstance(head_depth, Tensor) else head_depth
        self.w2c, self.K = head_cams.w2c.float(), head_cams.K.float()  # the cameras it was lifted with

    def _lift_posed_window(self, win: _Window, head_cams: Cameras, head_depth: Tensor) -> None:
        model, dev = self.backend.model, self.backend.device
        idx, new = self.windows[win.k], self.new_views[win.k]
        say(self.progress, f"window {win.k + 1}/{len(self.windows)}: {len(new)} views lifted")
        if not new:
            return
        imgs = self.images[idx].to(dev)
        if win.local["adapters"] is not None:
            get_adapters(model.vfm).load_state_dict(win.local["adapters"])
            enable_lora(model.vfm)
        with torch.no_grad():
            out, _, _, _ = model.run_vfm(imgs)
            loc_new = [idx.index(i) for i in new]
            pixel_feats = model.head.feature_dpt([p[0] for p, _ in out.feats], imgs)[loc_new]
        _lift_views(self.acc, head_depth[new].to(dev), self.conf[new].to(dev), imgs[loc_new], pixel_feats,
                    head_cams[new].to(dev), model.head.cfg.voxel)
        if win.local["adapters"] is not None:
            disable_lora(model.vfm)

    def summary(self, info: DistInfo) -> dict[str, Any]:
        """The report for summary.json's ``windows`` block."""
        windows = self.windows
        out = {"windows": self.report, "window": len(windows[0]),
               "overlap": len(set(windows[0]) & set(windows[1])) if len(windows) > 1 else 0}
        if info.enabled:
            out["ranks"] = info.world_size
        if self.lift_report:
            out["lift"] = self.lift_report
        return out

    def decode(self, parts: list[VoxelAccumulator], max_voxels: int | None) -> tuple[Prediction, int, bool]:
        """Rank 0: the accumulators merged, the U-Net and decoder on the fused grid (tiled beyond
        ``max_voxels``), the prediction in the output frame; (prediction, voxels, tiled)."""
        acc = self.acc
        if isinstance(acc, SpilledGrid):
            return self._decode_spilled(acc)
        for other in parts[1:]:
            acc.merge(other)
        voxels = acc.result()
        if len(voxels) == 0:
            raise InputError("no valid pixels to lift (all depths non-finite or non-positive)")
        with torch.no_grad():
            decoded = refine_decode_tiled(self.backend.model.head, voxels, max_voxels=max_voxels)
        g = decoded.gaussians if self.u2h is None else gaussians_to_user(decoded.gaussians, self.u2h)
        cams, depth, pose = self._output_frame()
        pred = Prediction(g.detach(), cams, depth, self.conf, voxels=len(voxels), pose_cameras=pose,
                          gaussian_conf=voxels.conf[decoded.voxel].detach())
        return pred, len(voxels), max_voxels is not None and len(voxels) > max_voxels

    def _output_frame(self) -> tuple[Cameras, Tensor | ViewStack, Cameras]:
        """(cameras, depth, pose cameras) in the output frame: unposed, window 0's frame (the head's);
        posed, the user's (depth over the head frame's scale; a stack's views one at a time)."""
        if self.u2h is None:
            cams = Cameras(self.w2c, self.K, self.H, self.W)
            return cams, self.depth, cams
        inv = self.u2h.inverse()
        cams = Cameras(inv.apply_w2c(self.w2c.to(inv.R.dtype)).float(), self.K, self.H, self.W)
        s = float(self.u2h.s)
        if isinstance(self.depth, Tensor):
            return cams, self.depth / s, self.pose
        depth = self.depth.like("depth")
        for i in range(len(depth)):
            depth[i] = self.depth[i] / s
        return cams, depth, self.pose

    def _decode_spilled(self, grid: SpilledGrid) -> tuple[Prediction, int, bool]:
        """:meth:`decode` with the grid, the scene and the per-view depth on disk: the prediction's
        ``scene`` holds the Gaussians (``gaussians`` is None), its depth and conf are stacks."""
        head = self.backend.model.head
        grid.finish(spill_tiling(head.unet)[1])
        if grid.num_voxels == 0:
            raise InputError("no valid pixels to lift (all depths non-finite or non-positive)")
        say(self.progress, f"decoding {grid.num_voxels} voxels in {len(grid.buckets())} tiles from disk ...")
        u2h = self.u2h
        with torch.no_grad():
            scene = decode_spilled(head, grid, self.spill / "scene", max_voxels=SPILL_MAX_VOXELS,
                                   to_user=None if u2h is None else (lambda g: gaussians_to_user(g, u2h)))
        cams, depth, pose = self._output_frame()
        pred = Prediction(None, cams, depth, self.conf, voxels=grid.num_voxels, pose_cameras=pose,
                          scene=scene)
        return pred, grid.num_voxels, True


def predict_windows(backend: VoxelTTOBackend, images: Tensor, windows: list[list[int]],
                    cameras: Cameras | None = None, *, steps: int = 20, depth_refine: bool | None = None,
                    progress: bool = True, max_voxels: int | None = None, fit_stride: int = 4,
                    dist: DistInfo | None = None, masks: Tensor | None = None, spill=None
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

    spill: a folder of the caller's (empty or new) for what grows with the views: the per-view
    depth and confidence (:class:`~voxeltto.core.viewstack.ViewStack`), the fused grid and the
    decoded scene (:mod:`voxeltto.head.out_of_core`, tiles of :func:`spill_tiling`), so memory
    holds a window, a tile and a few views, not N. ``images`` may then be a stack too. The
    prediction's Gaussians are then on disk (``pred.scene``; :meth:`Prediction.loaded` reads
    them), in tile order; one process only (no ``dist``).
    """
    if not isinstance(backend, VoxelTTOBackend):
        raise ConfigError("windowed runs need the VoxelTTO model backend (voxeltto.pipeline.load_backend)")
    check_windows(windows, images.shape[0])
    info = dist or DistInfo()
    if spill is not None and info.enabled:
        raise ConfigError("a spill folder (out-of-core windows) runs in one process, not under torchrun")
    run = _WindowRun(backend, images, windows, cameras, steps, masks, fit_stride, progress and info.is_main,
                     None if spill is None else Path(spill))
    for r0 in range(0, len(windows), info.world_size):
        mine = r0 + info.rank
        local = run.predict(mine) if mine < len(windows) else None
        for win in all_gather_object(local.shared() if local is not None else None, info):
            if win is not None:
                run.place(win, local)
        if local is not None and cameras is not None:  # placed: only its adapters are needed now
            local.depth = local.conf = None
            run.posed_windows.append(local)
        del local
    if cameras is not None:
        run.lift_posed(depth_refine)
    report = run.summary(info)
    parts = gather_object(run.acc, info)
    if parts is None:  # not rank 0: its share is with rank 0 now
        return None, report
    pred, voxels, tiled = run.decode(parts, max_voxels)
    report.update({"voxels": voxels, "tiled": tiled})
    return pred, report
