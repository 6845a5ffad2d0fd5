"""The head's training loss: rendered depth and RGB against the clip and the frozen VFM.

``L = w_depth * L1(D, D_gt) + w_align * L1(D, align(D_vfm -> D)) + w_rgb * L1(I, I_gt)
+ w_ssim * (1 - SSIM(I, I_gt))`` (paper weights 0.25, 0.25, 0.9, 1.0), where D, I are the
depth (camera z) and colour rendered at the clip's own views.

Masks. A depth pixel counts only where the renderer says the depth is valid (the V renderer's
``valid`` mask, else alpha > 0) **and** the reference is finite and > 0 (datasets mark missing
depth with 0). A view without any valid pixel adds nothing (it does not produce NaN).

Alignment to the VFM depth. The frozen VFM predicts depth in its own frame, whose scale need not
match the frame the Gaussians are rendered in, so its depth is first mapped onto the rendered
depth by a per-view least-squares fit over the valid pixels, computed without gradient
(a stop-gradient target, the VFM being frozen anyway):

* ``scale`` (default): ``s = sum(D * V) / sum(V * V)``, target ``s * V``;
* ``scale_shift``: ``(s, b) = argmin sum(s V + b - D)^2``, target ``s * V + b``;
* ``none``: target ``V`` as is (only right when both share a frame).

The term is then the masked mean of ``|D - target|``. It therefore asks the rendered depth to
have the VFM's *shape* (relative depth) while the ground-truth term fixes its scale.

Depth units. With ``depth_norm="mean"`` both depth terms are divided by the clip's mean valid
ground-truth depth (a constant, no gradient), so an outdoor clip of tens of metres and a room of
a few metres weigh alike; ``"none"`` (default, the paper's form) keeps the clip's units.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from voxeltto.metrics.image import ssim_loss

from .config import LossConfig

__all__ = ["TrainPrediction", "masked_l1", "align_depth", "head_loss"]


@dataclass
class TrainPrediction:
    """What a model gives the loss for one clip of N views at H x W.

    rgb: (N, 3, H, W) rendered colour; depth: (N, H, W) rendered camera-z depth;
    depth_valid: (N, H, W) bool, where ``depth`` is defined (None: alpha > 0.5 if alpha is
    given, else everywhere); alpha: (N, H, W) or None; vfm_depth: (N, H, W) the frozen VFM's
    depth, or None; extra: free-form tensors for logging.
    """

    rgb: Tensor
    depth: Tensor
    depth_valid: Tensor | None = None
    alpha: Tensor | None = None
    vfm_depth: Tensor | None = None

    def valid_mask(self) -> Tensor:
        if self.depth_valid is not None:
            return self.depth_valid.bool()
        if self.alpha is not None:
            return self.alpha > 0.5
        return torch.ones_like(self.depth, dtype=torch.bool)


def _ref_ok(ref: Tensor) -> Tensor:
    return torch.isfinite(ref) & (ref > 0)


def masked_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean |pred - target| over ``mask`` (all (N, H, W)); 0 (with a graph) when the mask is empty."""
    # Zero both sides before subtracting: inf/NaN outside the mask must not reach the gradient.
    p = torch.where(mask, pred, torch.zeros_like(pred))
    t = torch.where(mask, target, torch.zeros_like(target))
    return (p - t).abs().sum() / mask.sum().clamp_min(1).to(pred.dtype)


def align_depth(source: Tensor, target: Tensor, mask: Tensor, mode: str = "scale") -> Tensor:
    """``source`` (N, H, W) mapped per view onto ``target`` by least squares over ``mask``.

    mode ``scale``: s V; ``scale_shift``: s V + b; ``none``: V. Views with an empty mask (or a
    degenerate fit) are returned unchanged. No gradient flows through the fitted (s, b).
    """
    if mode == "none":
        return source
    if mode not in ("scale", "scale_shift"):
        raise ValueError(f"align mode must be 'scale', 'scale_shift' or 'none', got {mode!r}")
    with torch.no_grad():
        m = mask.to(torch.float64).flatten(1)
        v = torch.where(mask, source, 0).to(torch.float64).flatten(1)
        d = torch.where(mask, target, 0).to(torch.float64).flatten(1)
        n = m.sum(1)
        if mode == "scale":
            vv = (v * v * m).sum(1)
            ok = vv > 1e-12
            s = torch.where(ok, (v * d * m).sum(1) / vv.clamp_min(1e-12), torch.ones_like(vv))
            b = torch.zeros_like(s)
        else:
            sv, sd = (v * m).sum(1), (d * m).sum(1)
            svv, svd = (v * v * m).sum(1), (v * d * m).sum(1)
            det = n * svv - sv * sv
            ok = (n >= 2) & (det.abs() > 1e-12 * (n * svv).clamp_min(1e-30))
            safe = torch.where(ok, det, torch.ones_like(det))
            s = torch.where(ok, (n * svd - sv * sd) / safe, torch.ones_like(det))
            b = torch.where(ok, (svv * sd - sv * svd) / safe, torch.zeros_like(det))
        s = s.to(source.dtype).view(-1, 1, 1)
        b = b.to(source.dtype).view(-1, 1, 1)
    return source * s + b


def head_loss(pred: TrainPrediction, images: Tensor, gt_depth: Tensor | None, cfg: LossConfig
              ) -> tuple[Tensor, dict[str, Tensor]]:
    """The weighted loss (scalar) and its detached parts (see the module docstring).

    images: (N, 3, H, W) in [0, 1]; gt_depth: (N, H, W) camera z with 0 = missing, or None
    (then the depth term is 0). Computed in float32 when the model ran in bf16/fp16.
    """

    def f32(x: Tensor) -> Tensor:  # bf16/fp16 outputs of autocast -> float32; float64 stays (gradcheck)
        return x if x.dtype in (torch.float32, torch.float64) else x.float()

    rgb = f32(pred.rgb)
    images = images.to(rgb.dtype)
    if rgb.shape != images.shape:
        raise ValueError(f"rendered rgb {tuple(rgb.shape)} and images {tuple(images.shape)} differ in shape")
    depth = f32(pred.depth)
    if depth.shape != (rgb.shape[0],) + rgb.shape[2:]:
        raise ValueError(f"rendered depth must be (N, H, W) = {(rgb.shape[0],) + tuple(rgb.shape[2:])}, "
                         f"got {tuple(depth.shape)}")
    valid = pred.valid_mask() & torch.isfinite(depth)
    zero = depth.new_zeros(())
    norm = 1.0
    if cfg.depth_norm == "mean" and gt_depth is not None:
        ok = _ref_ok(gt_depth)
        if bool(ok.any()):
            norm = float(gt_depth[ok].double().mean())
    parts: dict[str, Tensor] = {}
    parts["rgb"] = (rgb - images).abs().mean() if cfg.rgb > 0 else zero
    parts["ssim"] = ssim_loss(rgb, images) if cfg.ssim > 0 else zero
    if gt_depth is not None and cfg.depth > 0:
        if gt_depth.shape != depth.shape:
            raise ValueError(f"ground-truth depth {tuple(gt_depth.shape)} != rendered {tuple(depth.shape)}")
        gt = gt_depth.to(depth.dtype)
        parts["depth"] = masked_l1(depth / norm, gt / norm, valid & _ref_ok(gt))
    else:
        parts["depth"] = zero
    if pred.vfm_depth is not None and cfg.align > 0:
        vfm = pred.vfm_depth.to(depth.dtype).detach()
        m = valid & _ref_ok(vfm)
        target = align_depth(vfm, depth.detach(), m, cfg.align_mode)
        parts["align"] = masked_l1(depth / norm, target / norm, m)
    else:
        parts["align"] = zero
    total = (cfg.depth * parts["depth"] + cfg.align * parts["align"] + cfg.rgb * parts["rgb"]
             + cfg.ssim * parts["ssim"])
    return total, {k: v.detach() for k, v in parts.items()}
