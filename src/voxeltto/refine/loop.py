"""``refine``: optimise a scene's Gaussians (and, unposed, its cameras) against its input views.

One step (3DGS's recipe, :class:`~voxeltto.refine.config.RefineConfig` holds every choice):

    i      = the next view of a shuffled pass over the inputs
    out    = render(G, camera_i, mode, sh_degree = the bands switched on so far)
    loss   = (1 - l) |out.rgb - I_i|_1 + l (1 - SSIM(out.rgb, I_i))
             + w_d mean(|out.depth - d0_i| / d0_i  over pixels valid in both)
    Adam on each group at its own rate; the means' rate is lr_means * extent, decayed
    exponentially to lr_means_final * extent over the run
    density control every densify_every steps (:mod:`voxeltto.refine.strategy`)

``d0_i`` is the start scene's own depth at camera i, rendered once before the first step (its
median depth under V): the depth term holds the geometry the feed-forward pass produced while the
appearance sharpens. The extent is 3DGS's: 1.1 x the largest distance of an input camera centre
from their mean (the distance of the scene's points from it when the cameras nearly coincide).

With ``filter3d`` every Gaussian is rendered through Mip-Splatting's 3D filter at the input
cameras' sampling (:mod:`voxeltto.render.filter3d`; the variances follow their rows through
density control) and the result has it folded in. With ``recolor`` the start's colours are first
re-estimated from the views (:func:`voxeltto.refine.init.recolor_from_views`).

Masks (N, H, W) bool restrict every term to the kept pixels (SSIM: the masked target pixels
take the render's value, as the input-view metrics do). The curve records, every ``eval_every``
steps and at the end: the step, the optimisation seconds so far (evaluation excluded), the mean
PSNR of the training renders since the previous point (each view as it was optimised), the
held-out views' PSNR when test views are given, and the Gaussian count.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from voxeltto.core import Cameras, Gaussians, interrupts
from voxeltto.core.errors import InputError
from voxeltto.core.geometry import camera_centers
from voxeltto.metrics import psnr, ssim
from voxeltto.render import render
from voxeltto.render.filter3d import fold, sampling_variance
from voxeltto.tto import Adam

from .config import RefineConfig
from .init import recolor_from_views
from .params import GROUPS, CameraCorrection, to_gaussians, to_params
from .strategy import DensityStats, densify_and_prune, screen_grad_norm

__all__ = ["RefineResult", "refine", "scene_extent"]


@dataclass
class RefineResult:
    """What :func:`refine` returns: the refined scene (float32, detached) and cameras, the curve
    (list of {"step", "seconds", "input_psnr", "test_psnr", "gaussians"}), the density-control
    log, the config, and whether an interrupt ended it early (``steps`` then counts the steps done)."""

    gaussians: Gaussians
    cameras: Cameras
    curve: list[dict[str, Any]]
    density: list[dict[str, int]] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    steps: int = 0
    seconds: float = 0.0
    interrupted: bool = False
    pose_opt: bool = False

    def summary(self) -> dict[str, Any]:
        """The summary.json block."""
        return {"steps": self.steps, "seconds": round(self.seconds, 3), "interrupted": self.interrupted,
                "pose_opt": self.pose_opt, "gaussians": len(self.gaussians), "curve": self.curve,
                "density": self.density, "config": self.config}


def scene_extent(cameras: Cameras, points: Tensor | None = None) -> float:
    """3DGS's ``cameras_extent``: 1.1 x the largest camera-centre distance from the centres' mean;
    with ``points`` given, at least a tenth of their spread about that mean (cameras that nearly
    coincide would otherwise freeze the means)."""
    c = camera_centers(cameras.w2c.double())
    mid = c.mean(0)
    r = float((c - mid).norm(dim=-1).max()) * 1.1
    if points is not None and len(points):
        r = max(r, 0.1 * float((points.double() - mid).norm(dim=-1).median()))
    return r if r > 0 else 1.0


def _start_degree(sh: Tensor) -> int:
    """The highest SH band with a non-zero coefficient."""
    deg = int(round(math.sqrt(sh.shape[1]))) - 1
    for d in range(deg, 0, -1):
        if bool((sh[:, d * d:(d + 1) ** 2] != 0).any()):
            return d
    return 0


def _photometric(rgb: Tensor, target: Tensor, mask: Tensor | None, w_ssim: float) -> Tensor:
    if mask is None:
        l1 = (rgb - target).abs().mean()
        tgt = target
    else:
        m = mask[None, None].to(rgb.dtype)
        l1 = ((rgb - target).abs() * m).sum() / (3 * m.sum()).clamp_min(1)
        tgt = torch.where(mask[None, None], target, rgb.detach())
    if w_ssim == 0 or min(rgb.shape[-2:]) < 11:
        return l1
    return (1 - w_ssim) * l1 + w_ssim * (1 - ssim(rgb, tgt, reduction="mean"))


def _depth_of(out) -> tuple[Tensor, Tensor]:
    """(depth (H, W), valid (H, W)) of a one-view render."""
    d = out.depth[0]
    valid = (out.valid[0] if out.valid is not None else out.alpha[0] > 0.5) & (d > 0) & torch.isfinite(d)
    return d, valid


@torch.no_grad()
def _test_psnr(g: Gaussians, cams: Cameras, images: Tensor, mode: str, degree: int) -> float:
    vals = [float(psnr(render(g, cams[i], mode=mode, sh_degree=degree).rgb, images[i:i + 1]).mean())
            for i in range(len(cams))]
    return sum(vals) / len(vals)


def refine(gaussians: Gaussians, images: Tensor, cameras: Cameras, config: RefineConfig | None = None, *,
           posed: bool = True, masks: Tensor | None = None, test_images: Tensor | None = None,
           test_cameras: Cameras | None = None, keep_partial: bool = False, progress: bool = True,
           background: Tensor | None = None,
           on_point: Callable[[int, Gaussians, Cameras], dict[str, Any]] | None = None) -> RefineResult:
    """Optimise ``gaussians`` against ``images`` (N, 3, H, W) seen by ``cameras`` (module doc).

    posed: the cameras were given (they stay fixed unless ``config.pose_opt`` is True); unposed
    scenes refine their cameras by default. test_images / test_cameras: held-out views for the
    curve (in the scene's frame). keep_partial: on Ctrl-C return the scene so far (``interrupted``
    set) instead of raising KeyboardInterrupt. on_point(step, gaussians, cameras): called at each
    point of the curve with the scene and the (corrected) input cameras so far; the entries of the
    dict it returns join the curve's row (a benchmark's own metrics). Runs on the device of
    ``gaussians`` (the compiled CPU kernels on the CPU)."""
    cfg = (config or RefineConfig()).validate()
    if images.dim() != 4 or images.shape[1] != 3 or len(images) != len(cameras):
        raise InputError(f"refine: images must be (N, 3, H, W) with one camera each, got "
                         f"{tuple(images.shape)} for {len(cameras)} cameras")
    if tuple(images.shape[-2:]) != (cameras.height, cameras.width):
        raise InputError(f"refine: the images are {tuple(images.shape[-2:])} but the cameras are "
                         f"{cameras.height}x{cameras.width}")
    if len(gaussians) == 0:
        raise InputError("refine: the scene holds no Gaussians")
    if (test_images is None) != (test_cameras is None):
        raise InputError("refine: pass test_images and test_cameras together")
    dev = gaussians.device
    images = images.to(dev, torch.float32)
    masks = None if masks is None else masks.to(dev).bool()
    pose_opt = (not posed) if cfg.pose_opt is None else bool(cfg.pose_opt)
    if cfg.recolor:
        gaussians, _ = recolor_from_views(gaussians, images, cameras, mode=cfg.render_mode)
    extent = scene_extent(cameras, gaussians.means.detach())
    params = to_params(gaussians)
    rates = {"means": cfg.lr_means * extent, "log_scales": cfg.lr_scales, "quats": cfg.lr_quats,
             "logit_opacities": cfg.lr_opacities, "sh0": cfg.lr_sh0, "shN": cfg.lr_shN}
    opts = {k: Adam([params[k]], lr=rates[k], eps=1e-15) for k in GROUPS}
    corr = CameraCorrection(cameras, extent, CameraCorrection.median_depths(cameras, gaussians.means.detach())
                            if pose_opt else None)
    pose_adam = [Adam([corr.rot], lr=cfg.lr_pose), Adam([corr.trans], lr=cfg.lr_pose),
                 Adam([corr.log_f], lr=cfg.lr_focal)] if pose_opt else []
    gen = torch.Generator().manual_seed(int(cfg.seed))
    max_deg = gaussians.sh_degree
    degree = _start_degree(gaussians.sh)
    n = len(cameras)
    depth0 = None
    if cfg.depth_weight > 0:
        with torch.no_grad():
            start = fold(gaussians, sampling_variance(gaussians.means.detach(), cameras)) if cfg.filter3d \
                else gaussians
            depth0 = [_depth_of(render(start, cameras[i], mode=cfg.render_mode, background=background))
                      for i in range(n)]
    # the 3D filter at the refinement's own sampling (the input cameras): rendered through, and
    # folded into the result, so that the optimiser cannot shrink a Gaussian below it
    carry = {"var": sampling_variance(gaussians.means.detach().float(), cameras)} if cfg.filter3d else {}

    def scene(p: dict[str, Tensor]) -> Gaussians:
        g = to_gaussians(p)
        return fold(g, carry["var"]) if carry else g

    stats = DensityStats.zeros(len(gaussians))
    stop_densify = int(cfg.densify_stop_frac * cfg.steps)
    curve: list[dict[str, Any]] = []
    density: list[dict[str, int]] = []
    run_psnr: list[float] = []
    order: list[int] = []
    spent = 0.0
    done = 0
    interrupted = False

    def point(step: int) -> None:
        g = scene({k: v.detach() for k, v in params.items()})
        row: dict[str, Any] = {"step": step, "seconds": round(spent, 3),
                               "input_psnr": (sum(run_psnr) / len(run_psnr)) if run_psnr else None,
                               "gaussians": len(g)}
        if test_images is not None:
            row["test_psnr"] = _test_psnr(g, test_cameras, test_images.to(dev), cfg.render_mode, degree)
        if on_point is not None:
            row.update(on_point(step, g, corr.cameras() if pose_opt else cameras))
        run_psnr.clear()
        curve.append(row)

    if cfg.steps and (test_images is not None or on_point is not None):
        point(0)
    bar = tqdm(total=cfg.steps, desc=f"refine ({cfg.render_mode})", disable=not progress, leave=False)
    try:
        for step in range(cfg.steps):
            t0 = time.perf_counter()
            if not order:
                order = torch.randperm(n, generator=gen).tolist()
            i = order.pop()
            if degree < max_deg and step > 0 and step % cfg.sh_interval == 0:
                degree += 1
            frac = step / max(1, cfg.steps - 1)
            opts["means"].lr = rates["means"] * (cfg.lr_means_final / cfg.lr_means) ** frac \
                if cfg.lr_means > 0 else 0.0
            for o, lr in zip(pose_adam, (cfg.lr_pose, cfg.lr_pose, cfg.lr_focal)):
                o.lr = lr * cfg.pose_decay ** frac
            cam = corr.camera(i) if pose_opt else cameras[i]
            g = scene(params)
            out = render(g, cam, mode=cfg.render_mode, sh_degree=degree, background=background)
            target = images[i:i + 1]
            m = None if masks is None else masks[i]
            loss = _photometric(out.rgb, target, m, cfg.ssim_weight)
            if depth0 is not None:
                d, ok = _depth_of(out)
                d_ref, ok_ref = depth0[i]
                both = ok & ok_ref if m is None else ok & ok_ref & m
                if bool(both.any()):
                    loss = loss + cfg.depth_weight * ((d - d_ref).abs() / d_ref.clamp_min(1e-6))[both].mean()
            for o in (*opts.values(), *pose_adam):
                o.zero_grad()
            loss.backward()
            # the update as a whole or not at all: an interrupt is held until it is done, so that a
            # kept partial scene never has half-updated or half-densified rows
            with interrupts.critical(), torch.no_grad():
                if cfg.densify and step < stop_densify and params["means"].grad is not None:
                    norm, seen = screen_grad_norm(params["means"].detach(), params["means"].grad, cam)
                    stats.add(norm, seen)
                for o in opts.values():
                    o.step()
                if pose_adam:
                    for t in (corr.rot, corr.trans):  # view 0 holds the frame (it has no pose terms)
                        if t.grad is not None:
                            t.grad[0] = 0.0
                    for o in pose_adam:
                        o.step()
                run_psnr.append(float(psnr(out.rgb.detach(), target,
                                           mask=None if m is None else m[None]).mean()))
                done = step + 1
                grow_now = cfg.densify_start <= done <= stop_densify and done % cfg.densify_every == 0
                if cfg.densify and grow_now:
                    rec = densify_and_prune(params, opts, stats, extent=extent,
                                            grad_threshold=cfg.grad_threshold,
                                            dense_frac=cfg.dense_frac, prune_opacity=cfg.prune_opacity,
                                            max_gaussians=cfg.max_gaussians, generator=gen, carry=carry)
                    density.append({"step": done, **rec})
                    stats = DensityStats.zeros(rec["gaussians"])
            spent += time.perf_counter() - t0
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}", psnr=f"{run_psnr[-1]:.2f}",
                            n=len(params["means"]))
            if done % cfg.eval_every == 0 and done < cfg.steps:
                point(done)
    except BaseException as e:
        # Ctrl-C, or an error it provoked inside a library (interrupts.requested())
        if not keep_partial or not (isinstance(e, KeyboardInterrupt) or interrupts.requested()):
            raise
        interrupts.handled()  # the scene so far is kept: writing it must not count as interrupted
        interrupted = True
    finally:
        bar.close()
    if done:
        rec = densify_and_prune(params, opts, DensityStats.zeros(len(params["means"])), extent=extent,
                                grad_threshold=cfg.grad_threshold, dense_frac=cfg.dense_frac,
                                prune_opacity=cfg.prune_opacity, max_gaussians=cfg.max_gaussians,
                                generator=gen, grow=False, carry=carry)
        if rec["pruned"]:
            density.append({"step": done, **rec})
        point(done)
    with torch.no_grad():
        g = scene({k: v.detach() for k, v in params.items()})
        g = Gaussians(g.means.float().cpu(), g.quats.float().cpu(), g.scales.float().cpu(),
                      g.opacities.float().cpu(), g.sh.float().cpu())
    cams = corr.cameras() if pose_opt else cameras.to(dtype=torch.float32)
    return RefineResult(g, cams, curve, density, cfg.to_dict(), done, spent, interrupted, pose_opt)
