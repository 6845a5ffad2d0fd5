"""A finished reconstruction: its type, and how its scene is rendered and scored at given views.

:class:`Reconstruction` is what :func:`voxeltto.pipeline.run.reconstruct` returns, what
:mod:`.refinement` refines and :mod:`.outputs` writes; :func:`render_views` renders a scene one
view at a time, :func:`evaluate_views` scores held-out views (placing them in an unposed scene's
frame first).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import InputError
from voxeltto.data.views import Views
from voxeltto.metrics import align_poses, depth_metrics, psnr, rgb_metrics, ssim
from voxeltto.render import RenderMode, render

__all__ = ["Reconstruction", "evaluate_views", "input_metrics", "render_views"]


@dataclass
class Reconstruction:
    """A finished run: inputs as used, outputs in the output frame, and the summary."""

    views: Views
    posed: bool
    gaussians: Gaussians
    cameras: Cameras
    depth: Tensor
    conf: Tensor
    renders: Tensor
    render_depth: Tensor
    render_alpha: Tensor
    summary: dict[str, Any]
    gaussian_conf: Tensor | None = None  # (G,) each Gaussian's voxel confidence (scene.ply "confidence")


def render_views(gaussians: Gaussians, cameras: Cameras, mode: RenderMode = "V", *,
                 progress: bool = False, median_bisect: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """RGB (N, 3, H, W), depth (N, H, W) camera z (0 = invalid) and alpha (N, H, W), one view at a
    time so memory stays bounded by one image. ``median_bisect`` > 0: V's median depth by that
    many bisection steps (the paper's; :func:`voxeltto.render.render` ``median_newton=False``),
    0: Newton-bisection to convergence."""
    kw = {} if median_bisect == 0 else {"median_newton": False, "median_iters": int(median_bisect)}
    rgb, depth, alpha = [], [], []
    with torch.no_grad():
        for i in tqdm(range(len(cameras)), desc=f"render ({mode})", disable=not progress, leave=False):
            out = render(gaussians, cameras[i], mode=mode, **kw)
            rgb.append(out.rgb.clamp(0, 1).float().cpu())
            d = out.depth
            if out.valid is not None:
                d = torch.where(out.valid, d, torch.zeros_like(d))
            depth.append(d.float().cpu())
            alpha.append(out.alpha.float().cpu())
    return torch.cat(rgb), torch.cat(depth), torch.cat(alpha)


def input_metrics(renders: Tensor, images: Tensor, mask: Tensor | None = None) -> dict[str, float]:
    """PSNR and SSIM of the renders against the images; with ``mask`` (N, H, W) bool both leave
    the masked-out pixels out (SSIM: those pixels of the target set to the render's, the map's mean
    over the kept pixels whose window lies in the image); every view keeps some pixels (checked
    when the masks are loaded)."""
    out = {"PSNR": float(psnr(renders, images, mask=mask, reduction="mean"))}
    if min(images.shape[-2:]) >= 11:
        if mask is None:
            out["SSIM"] = float(ssim(renders, images, reduction="mean"))
        else:
            # the masked pixels take the render's value, so that they agree in every window and
            # what the user masked cannot move the score; the map is averaged over the kept pixels
            target = torch.where(mask[:, None], images, renders.clamp(0, 1))
            smap = ssim(renders, target, reduction="map")  # (N, C, H - 2r, W - 2r)
            r = (images.shape[-1] - smap.shape[-1]) // 2
            keep = mask[:, None, r:mask.shape[-2] - r, r:mask.shape[-1] - r].expand_as(smap).to(smap.dtype)
            out["SSIM"] = float((smap * keep).sum() / keep.sum().clamp_min(1))
    return out


def evaluate_views(rec: Reconstruction, test: Views, *, input_cameras: Cameras | None = None,
                   renderer: RenderMode = "V", progress: bool = False,
                   median_bisect: int = 0) -> tuple[dict[str, float], Tensor, Tensor]:
    """Render ``test`` views (cameras in the user's frame) from ``rec`` and score them.

    Posed runs are already in the user's frame. An unposed run is in the model's frame: give the
    user-frame cameras of its input views as ``input_cameras`` and the test cameras are mapped
    into the model's frame with the first-camera alignment of the input trajectories (the TTO
    convention), rendered depth mapped back to user units. Returns ({"PSNR", "SSIM", and with
    ground-truth depth "AbsRel", "delta_1.25"}, renders (T, 3, H, W), depth (T, H, W) user units).
    """
    cams, s = test.cameras, 1.0
    if not rec.posed:
        if input_cameras is None:
            raise InputError("an unposed reconstruction is in the model's frame: pass input_cameras "
                             "(the user-frame cameras of its input views) to place the test views")
        _, sim = align_poses(rec.cameras, input_cameras, "first_camera")  # model -> user
        cams = Cameras(sim.inverse().apply_w2c(cams.w2c.double()).float(), cams.K, cams.height, cams.width)
        s = float(sim.s)
    renders, depth, _ = render_views(rec.gaussians, cams, renderer, progress=progress,
                                     median_bisect=median_bisect)
    depth = depth * s
    m = rgb_metrics(renders, test.images.float().cpu())["mean"]
    out = {"PSNR": float(m["psnr"]), "SSIM": float(m["ssim"])}
    if test.depths is not None:
        d = depth_metrics(depth, test.depths.float().cpu())
        out.update({"AbsRel": float(d["abs_rel"]), "delta_1.25": float(d["delta_1.25"])})
    return out, renders, depth

