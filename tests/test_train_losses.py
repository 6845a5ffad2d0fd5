"""Head loss, depth alignment, masks and the warm-up + cosine schedule."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.metrics.image import ssim
from voxeltto.train.config import LossConfig, OptimConfig, TrainConfig
from voxeltto.train.losses import TrainPrediction, align_depth, head_loss, masked_l1
from voxeltto.train.schedule import build_optimizer, warmup_cosine_lr


def _depth(n=2, h=12, w=14, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return 1.0 + 2.0 * torch.rand(n, h, w, generator=g, dtype=dtype)


def test_align_scale_recovers_exact_scale():
    gt = _depth()
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[0, :3] = False
    src = gt / torch.tensor([2.5, 0.4], dtype=gt.dtype).view(2, 1, 1)
    src[0, :3] = float("nan")  # outside the mask: must not matter
    out = align_depth(src, gt, mask, "scale")
    assert torch.allclose(out[mask], gt[mask], atol=1e-12)


def test_align_scale_shift_recovers_affine_map():
    gt = _depth()
    mask = torch.rand(gt.shape, generator=torch.Generator().manual_seed(1)) > 0.3
    src = (gt - 0.7) / 3.0
    out = align_depth(src, gt, mask, "scale_shift")
    assert torch.allclose(out[mask], gt[mask], atol=1e-10)
    # scale-only cannot absorb a shift: the residual stays
    assert (align_depth(src, gt, mask, "scale")[mask] - gt[mask]).abs().max() > 1e-2


def test_align_least_squares_scale_is_optimal():
    gt, src = _depth(seed=2), _depth(seed=3)
    mask = torch.ones_like(gt, dtype=torch.bool)
    out = align_depth(src, gt, mask, "scale")
    s = (out / src)[:, 0, 0]
    for i in range(2):
        def cost(k, i=i):
            return ((k * src[i] - gt[i]) ** 2).sum()
        assert cost(s[i]) <= cost(s[i] * 1.001) and cost(s[i]) <= cost(s[i] * 0.999)


def test_align_empty_mask_and_bad_mode():
    gt = _depth()
    empty = torch.zeros_like(gt, dtype=torch.bool)
    assert torch.equal(align_depth(gt * 3, gt, empty, "scale"), gt * 3)
    assert torch.equal(align_depth(gt * 3, gt, empty, "scale_shift"), gt * 3)
    with pytest.raises(ValueError, match="align mode"):
        align_depth(gt, gt, empty, "median")


def test_masked_l1_ignores_inf_outside_mask_and_empty_is_zero():
    pred = _depth(dtype=torch.float32).requires_grad_()
    target = _depth(seed=5, dtype=torch.float32)
    mask = torch.ones_like(target, dtype=torch.bool)
    target = target.clone()
    target[0, 0, 0] = float("inf")
    target[1, 2, 3] = float("nan")
    mask[0, 0, 0] = mask[1, 2, 3] = False
    loss = masked_l1(pred, target, mask)
    ref = (pred - target).abs()[mask].mean()
    assert torch.allclose(loss, ref)
    loss.backward()
    assert torch.isfinite(pred.grad).all()
    assert pred.grad[0, 0, 0] == 0 and pred.grad[1, 2, 3] == 0
    z = masked_l1(pred, target, torch.zeros_like(mask))
    assert float(z.detach()) == 0.0 and z.requires_grad


def _clip(n=2, h=16, w=16, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(n, 3, h, w, generator=g, dtype=dtype)
    gt = 1.0 + torch.rand(n, h, w, generator=g, dtype=dtype)
    gt[0, :4, :4] = 0.0  # missing depth
    return images, gt


def test_head_loss_parts_match_hand_computation():
    images, gt = _clip()
    g = torch.Generator().manual_seed(9)
    rgb = (images + 0.05 * torch.randn(images.shape, generator=g, dtype=images.dtype)).clamp(0, 1)
    depth = gt.clone() + 0.3
    depth[gt == 0] = 5.0
    valid = torch.ones_like(gt, dtype=torch.bool)
    valid[1, -2:] = False
    vfm = 0.5 * (depth - 0.3)  # right shape, other scale: the scale fit maps it to depth - 0.3
    vfm[gt == 0] = 0.0
    pred = TrainPrediction(rgb=rgb, depth=depth, depth_valid=valid, vfm_depth=vfm)
    cfg = LossConfig()
    total, parts = head_loss(pred, images, gt, cfg)
    m = valid & (gt > 0)
    exp_depth = (depth - gt).abs()[m].mean()
    exp_rgb = (rgb - images).abs().mean()
    exp_ssim = 1 - ssim(rgb, images).mean()
    # align target: per-view least-squares scale of vfm onto depth over m
    exp_align = []
    for i in range(2):
        v, d = vfm[i][m[i]], depth[i][m[i]]
        s = (v * d).sum() / (v * v).sum()
        exp_align.append((d - s * v).abs())
    exp_align = torch.cat(exp_align).mean()
    assert torch.allclose(parts["depth"], exp_depth)
    assert torch.allclose(parts["rgb"], exp_rgb)
    assert torch.allclose(parts["ssim"], exp_ssim)
    assert torch.allclose(parts["align"], exp_align)
    exp_total = 0.25 * exp_depth + 0.25 * exp_align + 0.9 * exp_rgb + 1.0 * exp_ssim
    assert torch.allclose(total, exp_total)
    # the weights are the paper's and configurable
    total2, _ = head_loss(pred, images, gt, LossConfig(depth=1.0, align=0.0, rgb=0.0, ssim=0.0))
    assert torch.allclose(total2, exp_depth)


def test_head_loss_perfect_prediction_is_zero_and_missing_depth_ok():
    images, gt = _clip()
    depth = torch.where(gt > 0, gt, torch.full_like(gt, 2.0))
    pred = TrainPrediction(rgb=images.clone(), depth=depth, vfm_depth=3.0 * depth)
    total, parts = head_loss(pred, images, gt, LossConfig())
    assert float(total) == pytest.approx(0.0, abs=1e-9)
    total, parts = head_loss(pred, images, None, LossConfig())
    assert float(parts["depth"]) == 0.0
    with pytest.raises(ValueError, match="rendered depth"):
        head_loss(TrainPrediction(rgb=images, depth=depth[:, :-1]), images, gt, LossConfig())


def test_head_loss_gradcheck_float64():
    images, gt = _clip(n=1, h=12, w=12)
    g = torch.Generator().manual_seed(4)
    rgb = (0.2 + 0.6 * torch.rand(images.shape, generator=g, dtype=torch.float64)).requires_grad_()
    depth = (gt + 0.5 + 0.1 * torch.rand(gt.shape, generator=g, dtype=torch.float64)).requires_grad_()
    vfm = gt + 1.5 + 0.05 * torch.rand(gt.shape, generator=g, dtype=torch.float64)

    # The alignment fit is a stop-gradient target, so finite differences (which see it move) are
    # compared with align_mode "none", where the target is fixed; the fitted modes are tested above.
    cfg = LossConfig(align_mode="none")

    def f(rgb, depth):
        return head_loss(TrainPrediction(rgb=rgb, depth=depth, vfm_depth=vfm), images, gt, cfg)[0]

    assert torch.autograd.gradcheck(f, (rgb, depth), eps=1e-6, atol=1e-6, fast_mode=True)


def test_warmup_cosine_values():
    kw = dict(lr=3e-6, min_lr=1e-8, warmup_steps=2000, total_steps=30000)
    assert warmup_cosine_lr(0, **kw) == pytest.approx(3e-6 / 2000)
    assert warmup_cosine_lr(999, **kw) == pytest.approx(3e-6 * 1000 / 2000)
    assert warmup_cosine_lr(1999, **kw) == pytest.approx(3e-6)
    assert warmup_cosine_lr(2000, **kw) == pytest.approx(3e-6)
    mid = 2000 + (30000 - 1 - 2000) / 2
    assert warmup_cosine_lr(int(mid), **kw) == pytest.approx((3e-6 + 1e-8) / 2, rel=1e-4)
    assert warmup_cosine_lr(29999, **kw) == pytest.approx(1e-8)
    assert warmup_cosine_lr(40000, **kw) == pytest.approx(1e-8)
    lrs = [warmup_cosine_lr(s, **kw) for s in range(2000, 30000, 500)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))


def test_scheduler_drives_optimizer_like_the_formula_and_paper_preset():
    cfg = OptimConfig(lr=0.1, min_lr=0.001, warmup_steps=3, steps=12)
    p = torch.nn.Parameter(torch.zeros(2))
    opt, sched = build_optimizer([p], cfg)
    assert isinstance(opt, torch.optim.Adam)
    seen = []
    for _ in range(14):
        seen.append(opt.param_groups[0]["lr"])
        p.grad = torch.ones(2)
        opt.step()
        sched.step()
    want = [warmup_cosine_lr(s, lr=0.1, min_lr=0.001, warmup_steps=3, total_steps=12) for s in range(14)]
    assert seen == pytest.approx(want, rel=1e-12)
    paper = TrainConfig.preset("paper").optim
    assert (paper.lr, paper.min_lr, paper.warmup_steps, paper.steps) == (3e-6, 1e-8, 2000, 30000)
    paper_loss = TrainConfig.preset("paper").loss
    assert (paper_loss.depth, paper_loss.align, paper_loss.rgb, paper_loss.ssim) == (0.25, 0.25, 0.9, 1.0)
    assert math.isclose(sched.min_lr_ratio, 0.01)


def test_head_loss_accepts_bf16_predictions_and_computes_in_float32():
    """What the CUDA bf16-autocast path hands the loss: bf16 maps in, a float32 loss out."""
    images, gt = _clip(dtype=torch.float32)
    depth = torch.where(gt > 0, gt, torch.full_like(gt, 2.0)) + 0.25
    pred32 = TrainPrediction(rgb=(images * 0.9).clamp(0, 1), depth=depth, vfm_depth=2 * depth)
    pred16 = TrainPrediction(rgb=pred32.rgb.bfloat16(), depth=depth.bfloat16(),
                             vfm_depth=(2 * depth).bfloat16())
    t32, _ = head_loss(pred32, images, gt, LossConfig())
    t16, _ = head_loss(pred16, images, gt, LossConfig())
    assert t16.dtype == torch.float32
    assert float(t16) == pytest.approx(float(t32), rel=2e-2)


def test_depth_norm_mean_divides_both_depth_terms_by_the_mean_gt_depth():
    images, gt = _clip()
    depth = gt.clone() + 0.3
    depth[gt == 0] = 5.0
    vfm = 0.5 * (depth - 0.3)
    vfm[gt == 0] = 0.0
    pred = TrainPrediction(rgb=images, depth=depth, vfm_depth=vfm)
    _, raw = head_loss(pred, images, gt, LossConfig())
    _, normed = head_loss(pred, images, gt, LossConfig(depth_norm="mean"))
    mean_gt = gt[gt > 0].mean()  # the clip's mean valid ground-truth depth
    assert torch.allclose(normed["depth"], 0.3 / mean_gt)  # |D - D_gt| = 0.3 everywhere valid
    assert torch.allclose(normed["align"], raw["align"] / mean_gt)
    # a clip and the same clip in 10x larger units give the same normalised loss
    pred10 = TrainPrediction(rgb=images, depth=10 * depth, vfm_depth=10 * vfm)
    _, big = head_loss(pred10, images, 10 * gt, LossConfig(depth_norm="mean"))
    assert torch.allclose(big["depth"], normed["depth"]) and torch.allclose(big["align"], normed["align"])
    _, big_raw = head_loss(pred10, images, 10 * gt, LossConfig())
    assert torch.allclose(big_raw["depth"], 10 * raw["depth"])
