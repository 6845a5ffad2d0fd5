"""The TTO loop: LoRA adapters of the frozen DA3 fitted to the given cameras, then the adapted
prediction mapped into the user's frame and units.

    res = run_tto(net, images, cameras)                 # cameras: Cameras of the given views
    res.cameras_user, res.depth_user                    # all N views, user frame and units
    g = gaussians_after_tto(model, images, res)         # voxel head on the adapted prediction

The VFM runs unposed (DA3 cannot be conditioned on a subset of cameras); views with cameras
supervise the predicted poses, views without are predicted. Per step only the adapted blocks
and the camera decoder run (the DPT head does not enter the loss); the blocks before the first
adapted one are computed once.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import Sim3
from voxeltto.head.lift import masked_depth
from voxeltto.head.normalize import gaussians_to_user
from voxeltto.vfm.lora import (
    LoRAAdapters,
    add_lora,
    forward_from_prefix,
    frozen_prefix,
    gradient_probe,
    init_from_gradient_probe,
)
from voxeltto.vfm.net import DA3Net, VFMOutput
from voxeltto.vfm.preprocess import imagenet_normalize

from .adam import Adam, cosine_lr
from .align import first_camera_frame, pose_errors, to_homogeneous
from .config import TTOConfig
from .losses import tto_loss
from .scale import fit_depth_scale, fit_view_scales

__all__ = ["TTOResult", "run_tto", "gaussians_after_tto", "pred_to_user_sim", "align_to_user", "optimize",
           "prepare_lift", "head_frame", "prepare_lift_over"]

log = logging.getLogger("voxeltto.tto")


@dataclass
class TTOResult:
    """output: the (adapted) VFM prediction, batch of 1, DA3's predicted frame;
    cameras_user / depth_user (N, H, W) / conf: all N views in the user's frame and units;
    pred_to_user: Sim3 predicted world -> user world; user_to_head: Sim3 user -> TTO frame
    (first given camera = identity, unit mean centre distance), the voxel head's frame;
    history: per step {loss, rot, trans, K, rot_err_deg, trans_err} (errors before that step's
    update); final_errors: per-view (rot_err_deg, trans_err) of the given views after TTO;
    skipped: why TTO did not run (None when it ran). cameras_lift / depth_lift: what the voxel
    head lifts (user frame and units; see ``TTOConfig.lift_cameras`` / ``scale_fit``), None
    without given cameras; scale_fit: the depth-scale fit's report (``tto.scale``); depth_refine:
    the photometric refinement's report (``tto.refine``), None when it did not run; lift_mask:
    (N, H, W) bool, the pixels the head lifts (None: all; ``TTOConfig.free_space``), free_space:
    that filter's report."""

    output: VFMOutput
    cameras_user: Cameras
    depth_user: Tensor
    conf: Tensor
    pred_to_user: Sim3
    user_to_head: Sim3
    view_ids: list[int]
    history: list[dict] = field(default_factory=list)
    final_errors: tuple[Tensor, Tensor] | None = None
    adapters: LoRAAdapters | None = None
    skipped: str | None = None
    cameras_lift: Cameras | None = None
    depth_lift: Tensor | None = None
    scale_fit: dict | None = None
    depth_refine: dict | None = None
    lift_mask: Tensor | None = None
    free_space: dict | None = None

    def lift_inputs(self) -> tuple[Cameras, Tensor]:
        """(cameras, depth) for the voxel head, user frame and units."""
        if self.cameras_lift is not None and self.depth_lift is not None:
            return self.cameras_lift, self.depth_lift
        return self.cameras_user, self.depth_user

    def head_inputs(self, user_to_head: Sim3 | None = None) -> tuple[Cameras, Tensor]:
        """:meth:`lift_inputs` in the head's frame (``user_to_head`` applied; another frame can be
        given, e.g. that of a longer sequence this run is a window of), NaN (not lifted) outside
        ``lift_mask``."""
        cams, depth = self.lift_inputs()
        u2h = self.user_to_head if user_to_head is None else user_to_head
        if not isinstance(depth, Tensor):  # views on disk (prepare_lift_over of ViewStacks)
            from .lift_views import head_depth_views

            return (Cameras(u2h.apply_w2c(cams.w2c), cams.K, cams.height, cams.width),
                    head_depth_views(depth, self.lift_mask, u2h))
        if self.lift_mask is not None:
            depth = masked_depth(depth, self.lift_mask)
        return Cameras(u2h.apply_w2c(cams.w2c), cams.K, cams.height, cams.width), depth * u2h.s


def prepare_lift(res: TTOResult, images: Tensor, gt: Cameras | None, cfg: TTOConfig, *,
                 scale_fitted: dict | None = None, mask: Tensor | None = None) -> TTOResult:
    """Fill ``res.cameras_lift`` / ``depth_lift`` / ``scale_fit`` (see :class:`TTOConfig`).

    mask: (N, H, W) bool, the user's pixels to keep (``reconstruct --masks``): the others get no
    depth, so they neither vote in the scale fits nor enter the refinement, nor are lifted.

    scale_fitted: the depth is already at its fitted scale (the report of that fit, e.g. one fit
    per window of a long sequence, :mod:`voxeltto.pipeline.windows`): the common factor is not
    fitted again; the per-view factors and the rest follow as usual."""

    if mask is not None:
        res.depth_user = masked_depth(res.depth_user, mask)
    if gt is None or len(res.view_ids) < 2:
        return res
    ids = res.view_ids
    cams = res.cameras_user
    if cfg.lift_cameras == "given":
        w2c, K = cams.w2c.clone(), cams.K.clone()
        w2c[ids], K[ids] = gt.w2c.to(w2c), gt.K.to(K)
        cams = Cameras(w2c, K, cams.height, cams.width)
    depth = res.depth_user
    info = None
    if cfg.scale_fit != "none":
        wd = 0.0 if cfg.scale_fit == "rgb" else 1.0
        wr = 0.0 if cfg.scale_fit == "depth" else 1.0
        if scale_fitted is not None:
            info = dict(scale_fitted)
        else:
            k, info = fit_depth_scale(depth[ids], cams[ids], conf=res.conf[ids], images=images[ids].float(),
                                      w_depth=wd, w_rgb=wr, span=cfg.scale_span)
            depth = depth * k
            log.info("depth scale fitted to the lift cameras: x%.4f (%s)", k, "used" if info["used"] else
                     info.get("reason", "kept"))
        if cfg.scale_per_view and info["used"]:
            kv, vinfo = fit_view_scales(depth[ids], cams[ids], conf=res.conf[ids], images=images[ids].float(),
                                        w_depth=wd, w_rgb=wr)
            depth = depth.clone()
            depth[ids] = depth[ids] * kv.to(depth)[:, None, None]
            info = {**info, "per_view": vinfo}
    if cfg.depth_refine:
        from .refine import refine_depth

        depth = depth.clone()
        depth[ids], rinfo = refine_depth(depth[ids], cams[ids], images[ids], span=cfg.refine_span,
                                         steps=cfg.refine_steps, window=cfg.refine_window,
                                         smooth=cfg.refine_smooth)
        res.depth_refine = rinfo
        log.info("depth refined photometrically: %.0f%% of the pixels moved, mean |log f| %.3f",
                 100 * rinfo["changed"], rinfo["mean_abs_log"])
    if cfg.free_space:
        from .refine import free_space_filter

        mask = torch.ones(depth.shape, dtype=torch.bool, device=depth.device)
        mask[ids], res.free_space = free_space_filter(depth[ids], cams[ids], tau=cfg.free_space_tau,
                                                      min_views=cfg.free_space_views)
        res.lift_mask = mask
        log.info("free-space filter: %.1f%% of the pixels not lifted", 100 * res.free_space["dropped"])
    res.cameras_lift, res.depth_lift, res.scale_fit = cams, depth, info
    return res


def head_frame(cameras: Cameras) -> Sim3:
    """The voxel head's frame of the given ``cameras`` (float32 Sim3 user -> head): the TTO
    normalisation, first camera = identity and unit mean centre distance, as :func:`run_tto`
    computes it for its own views (a windowed run uses the frame of all its cameras)."""
    _, _, g = first_camera_frame(cameras.w2c.detach().double())
    return Sim3(g.s.float(), g.R.float(), g.t.float())


def prepare_lift_over(images: Tensor, cameras: Cameras, predicted: Cameras, depth: Tensor, conf: Tensor,
                      cfg: TTOConfig, *, scale_fitted: dict, mask: Tensor | None = None) -> TTOResult:
    """:func:`prepare_lift` on a prediction assembled from several TTO runs (the windows of a
    long sequence, each run with ``cfg.window_only()``): ``predicted`` / ``depth`` / ``conf``
    are the N views' adapted cameras, depth and confidence in the user frame, ``cameras`` the
    N given ones, ``scale_fitted`` the report of the runs' own depth-scale fits. Everything the
    route prepares over all views at once (given-camera lift, per-view factors, refinement,
    filter) runs here, on the CPU, as in a single pass.

    ``depth`` may be a :class:`~voxeltto.core.viewstack.ViewStack` (and ``conf``, ``images``,
    ``mask`` stacks or tensors): the same steps then run view by view from and to disk
    (:mod:`voxeltto.tto.lift_views`), ``depth_lift`` and ``lift_mask`` are stacks, and
    :meth:`TTOResult.head_inputs` writes the head-frame depth to one more."""
    if not isinstance(depth, Tensor):
        from .lift_views import prepare_lift_views

        got = prepare_lift_views(images, cameras, predicted, depth, conf, cfg, scale_fitted=scale_fitted,
                                 mask=mask)
        res = TTOResult(output=None, cameras_user=predicted, depth_user=depth, conf=conf, pred_to_user=None,
                        user_to_head=None, view_ids=list(range(len(depth))))
        res.cameras_lift, res.depth_lift, res.lift_mask = got["cameras"], got["depth"], got["keep"]
        res.scale_fit, res.depth_refine = got["scale_fit"], got["depth_refine"]
        res.free_space = got["free_space"]
        return res
    res = TTOResult(output=None, cameras_user=predicted, depth_user=depth, conf=conf, pred_to_user=None,
                    user_to_head=None, view_ids=list(range(len(depth))))
    return prepare_lift(res, images.float().cpu(), cameras.to("cpu"), cfg, scale_fitted=scale_fitted,
                        mask=None if mask is None else mask.cpu())


def pred_to_user_sim(pred_w2c: Tensor, gt_w2c: Tensor) -> tuple[Sim3, Sim3, Sim3]:
    """(pred -> user, pred -> TTO frame, user -> TTO frame) from matching camera sets (M, 3|4, 4)."""
    _, _, sim_p = first_camera_frame(pred_w2c.detach().double())
    _, _, sim_g = first_camera_frame(gt_w2c.detach().double().to(pred_w2c.device))
    return sim_g.inverse().compose(sim_p), sim_p, sim_g


def _to(sim: Sim3, dtype) -> Sim3:
    return Sim3(sim.s.to(dtype), sim.R.to(dtype), sim.t.to(dtype))


def align_to_user(out: VFMOutput, ids: list[int], gt: Cameras | None, history=None, adapters=None,
                  skipped: str | None = None) -> TTOResult:
    """Express a VFM prediction (batch of 1) in the frame and units of the given cameras ``gt``
    of views ``ids`` (the documented first-camera + mean-distance alignment of both sets)."""
    history = [] if history is None else history
    cams = out.cameras(0)
    dtype = cams.w2c.dtype
    if gt is None:
        ident = Sim3.identity(dtype, cams.device)
        return TTOResult(out, cams, out.depth[0].detach(), out.depth_conf[0].detach(), ident, ident, ids,
                         history, None, adapters, skipped)
    p2u, _, sim_g = pred_to_user_sim(cams.w2c[ids], gt.w2c)
    p2u, sim_g = _to(p2u, dtype), _to(sim_g, dtype)
    cams_user = Cameras(p2u.apply_w2c(cams.w2c), cams.K, cams.height, cams.width)
    depth_user = out.depth[0].detach() * p2u.s
    errs = pose_errors(cams.w2c[ids], gt.w2c)
    return TTOResult(out, cams_user, depth_user, out.depth_conf[0].detach(), p2u, sim_g, ids, history,
                     errs, adapters, skipped)


def run_tto(net: DA3Net, images: Tensor, cameras: Cameras | None, view_ids: list[int] | None = None,
            cfg: TTOConfig | None = None, *, mask: Tensor | None = None) -> TTOResult:
    """Fit fresh LoRA adapters of ``net`` to ``cameras`` and return the adapted prediction.

    images: (N, 3, H, W) in [0, 1] (sides multiples of 14); cameras: the given cameras (user
    frame, any units) of the views ``view_ids`` (default: all N, in order). Fewer than 2 views
    or given cameras: TTO is skipped with a logged message and the frozen prediction returned
    (in the user frame when 2+ cameras allow the alignment, else in DA3's). mask: the pixels
    to lift (:func:`prepare_lift`).
    """
    cfg = cfg or TTOConfig()
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (N, 3, H, W) in [0, 1], got {tuple(images.shape)}")
    n, _, H, W = images.shape
    if cameras is not None:
        ids = list(range(n)) if view_ids is None else [int(i) for i in view_ids]
        if len(ids) != len(cameras):
            raise ValueError(f"{len(cameras)} cameras given for {len(ids)} view ids")
        if len(set(ids)) != len(ids) or any(not 0 <= i < n for i in ids):
            raise ValueError(f"view ids {ids} must be distinct indices into {n} views")
        if (cameras.height, cameras.width) != (H, W):
            raise ValueError(f"cameras are for {cameras.height}x{cameras.width} images, the images are "
                             f"{H}x{W} "
                             f"(resize the cameras with Cameras.resize)")
        cameras = cameras.to(device=images.device, dtype=torch.float32)
    else:
        ids = []
    net.eval()
    x = imagenet_normalize(images)[None]
    reason = None
    if n < 2:
        reason = "TTO skipped: a single view has no relative pose to supervise"
    elif cameras is None or len(cameras) < 2:
        reason = "TTO skipped: it needs cameras for at least 2 views"
    elif cfg.steps <= 0:
        reason = "TTO skipped: 0 steps requested (alignment only)"
    if reason is not None:
        log.warning(reason)
        if net.__dict__.get("_lora_adapters") is not None:
            from voxeltto.vfm.lora import disable_lora

            disable_lora(net)  # a previous scene's adapters must not leak into this one
        with torch.no_grad():
            out = net(x, ref_view_strategy=cfg.ref_view_strategy)
        usable = cameras if cameras is not None and len(cameras) >= 2 else None
        res = align_to_user(out, ids if usable is not None else [], usable, [], None, reason)
        return prepare_lift(res, images, usable, cfg, mask=mask)

    adapters = add_lora(net, rank=cfg.rank, blocks=cfg.adapted_blocks(net.cfg), alpha=cfg.alpha,
                        seed=cfg.seed)
    for name, p in adapters.named_parameters():
        p.requires_grad_(cfg.train_A or not name.endswith(".A"))
    opt = Adam([p for p in adapters.parameters() if p.requires_grad], lr=cfg.lr)  # torch's update (adam.py)
    cosine = cfg.schedule == "cosine" and cfg.steps > 1
    best_loss, best_state = math.inf, None
    prefix = frozen_prefix(net, x, ref_view_strategy=cfg.ref_view_strategy)
    gt_w2c, gt_K = cameras.w2c, cameras.K
    history: list[dict] = []
    best, stale = math.inf, 0
    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, desc="TTO", leave=False)
    for step in range(cfg.steps):
        probe = cfg.lora_init == "gradient" and step == 0
        if probe:  # B = 0: the loss is the frozen model's, its qkv-weight gradient sets A
            gradient_probe(adapters)
        _, w2c, K = net.predict_pose(prefix)
        loss, parts = tto_loss(to_homogeneous(w2c[0, ids]), K[0, ids], gt_w2c, gt_K, (H, W), cfg)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"TTO loss became {float(loss)} at step {step}")
        if cfg.keep_best and float(loss.detach()) < best_loss:  # the adapters it was computed with
            best_loss = float(loss.detach())
            best_state = {k: v.detach().clone() for k, v in adapters.state_dict().items()}
        opt.zero_grad()
        loss.backward()
        if probe:
            init_from_gradient_probe(adapters)
        opt.step(cosine_lr(cfg.lr, step, cfg.steps, 0.1 * cfg.lr) if cosine else cfg.lr)
        rot_e, tr_e = pose_errors(w2c[0, ids], gt_w2c)
        rec = dict(parts, step=step, rot_err_deg=float(rot_e.mean()), trans_err=float(tr_e.mean()))
        history.append(rec)
        log.info("TTO step %d: loss %.5f rot %.3f deg trans %.4f", step, rec["loss"], rec["rot_err_deg"],
                 rec["trans_err"])
        if bar is not None:
            bar.set_postfix(loss=f"{rec['loss']:.4f}", rot=f"{rec['rot_err_deg']:.2f}",
                            trans=f"{rec['trans_err']:.3f}")
            bar.update(1)
        if cfg.early_stop_loss > 0 and rec["loss"] < cfg.early_stop_loss:
            break
        if cfg.early_stop_patience > 0:
            if rec["loss"] < 0.99 * best:
                best, stale = rec["loss"], 0
            else:
                stale += 1
                if stale >= cfg.early_stop_patience:
                    break
    if bar is not None:
        bar.close()
    if cfg.keep_best and best_state is not None:
        with torch.no_grad():  # the last update's loss was never measured
            _, w2c, K = net.predict_pose(prefix)
            final, _ = tto_loss(to_homogeneous(w2c[0, ids]), K[0, ids], gt_w2c, gt_K, (H, W), cfg)
        if best_loss < float(final):
            adapters.load_state_dict(best_state)
            log.info("TTO: keeping the adapters of the lowest loss %.5f (last %.5f)", best_loss, float(final))
    with torch.no_grad():
        out = forward_from_prefix(net, prefix)
    return prepare_lift(align_to_user(out, ids, cameras, history, adapters, None), images, cameras, cfg,
                        mask=mask)


def gaussians_after_tto(model, images: Tensor, res: TTOResult):
    """Run the voxel head of ``model`` (a :class:`voxeltto.model.VoxelTTO`) on the adapted
    prediction and return (Gaussians in the user frame, the N cameras in the user frame).

    The head works in the TTO frame (``res.user_to_head``): the lift cameras and depth
    (:meth:`TTOResult.lift_inputs`) are mapped there, and the Gaussians are mapped back to the
    user's units.
    """

    cams_h, depth_h = res.head_inputs()
    feats = [p[0] for p, _ in res.output.feats]
    scale = float(res.user_to_head.s) if res.view_ids else None  # given cameras: the units are theirs
    h = model.head(feats, images, depth_h, res.conf, cams_h, user_scale=scale)
    return gaussians_to_user(h.decoded.gaussians, res.user_to_head), res.lift_inputs()[0]


def optimize(model, images: Tensor, cameras: Cameras | None, view_ids: list[int] | None = None,
             cfg: TTOConfig | None = None):
    """TTO + voxel head in one call for a :class:`voxeltto.model.VoxelTTO`.

    images: (N, 3, H, W) in [0, 1]; cameras: given cameras of ``view_ids`` (default all views).
    Returns (Gaussians in the user frame, the N cameras in the user frame, :class:`TTOResult`).
    When TTO is skipped without a usable camera pair, the frame is DA3's (``res.skipped`` says why).
    """
    res = run_tto(model.vfm, images, cameras, view_ids, cfg)
    with torch.no_grad():
        g, cams = gaussians_after_tto(model, images, res)
    return g, cams, res
