"""TTO alignment and losses: zero at agreement, Sim(3)/scale invariance, finite gradients."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.core.cameras import intrinsics_matrix
from voxeltto.core.geometry import Sim3, make_w2c, quat_to_rotmat
from voxeltto.tto import TTOConfig
from voxeltto.tto.align import first_camera_frame, pose_errors
from voxeltto.tto.losses import rotation_loss, tto_loss


def cams(m=5, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    w2c = make_w2c(quat_to_rotmat(torch.randn(m, 4, generator=g, dtype=dtype)),
                   torch.randn(m, 3, generator=g, dtype=dtype))
    K = intrinsics_matrix(torch.full((m,), 50.0, dtype=dtype), torch.full((m,), 55.0, dtype=dtype),
                          torch.full((m,), 21.0, dtype=dtype), torch.full((m,), 14.0, dtype=dtype))
    return w2c, K


def sim3(seed=1, s=2.5, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return Sim3(torch.tensor(s, dtype=dtype), quat_to_rotmat(torch.randn(4, generator=g, dtype=dtype)),
                torch.randn(3, generator=g, dtype=dtype))


HW = (28, 42)


def test_zero_at_agreement():
    w2c, K = cams()
    loss, parts = tto_loss(w2c, K, w2c, K, HW)
    assert float(loss) == pytest.approx(0.0, abs=1e-12)
    r, t = pose_errors(w2c, w2c)
    assert float(r.max()) < 1e-4 and float(t.max()) < 1e-6


def test_invariant_to_sim3_of_given_and_scale_of_prediction():
    gt, K = cams(seed=2)
    pred, _ = cams(seed=3)
    base, _ = tto_loss(pred, K, gt, K, HW)
    moved, _ = tto_loss(pred, K, sim3(4).apply_w2c(gt), K, HW)
    scaled, _ = tto_loss(sim3(5, s=0.01).apply_w2c(pred), K, gt, K, HW)
    assert float(base) > 0.1
    assert float(moved) == pytest.approx(float(base), rel=1e-9)
    assert float(scaled) == pytest.approx(float(base), rel=1e-9)
    # a 3x4 prediction works the same
    same, _ = tto_loss(pred[:, :3], K, gt, K, HW)
    assert float(same) == pytest.approx(float(base), rel=1e-12)


def test_rotation_loss_value_and_pose_error_angle():
    gt, K = cams(3, seed=6)
    pred = gt.clone()
    a = math.radians(10.0)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
                      dtype=torch.float64)
    pred[2, :3, :3] = Rz @ pred[2, :3, :3]
    pred[2, :3, 3] = Rz @ pred[2, :3, 3]  # same centre, camera turned by 10 degrees
    Rp, _, _ = first_camera_frame(pred)
    Rg, _, _ = first_camera_frame(gt)
    # 1/(2M) sum (3 - tr) with one view off by angle a: (2 - 2 cos a) / (2 * 3)
    assert float(rotation_loss(Rp, Rg)) == pytest.approx((2 - 2 * math.cos(a)) / 6, rel=1e-9)
    r, t = pose_errors(pred, gt)
    assert r.tolist() == pytest.approx([0.0, 0.0, 10.0], abs=1e-3)
    assert float(t.max()) < 1e-6


def test_intrinsics_term_normalised_by_image_size():
    gt, K = cams()
    K2 = K.clone()
    K2[:, 0, 0] *= 1.1
    cfg = TTOConfig(lambda_pose=0.0, lambda_K=1.0, beta_K=1e-6)
    l1, _ = tto_loss(gt, K2, gt, K, HW, cfg)
    # SmoothL1 ~ L1 here: mean over 4 values of |0.1 fx / W| (only fx differs)
    assert float(l1) == pytest.approx(0.1 * 50 / 42 / 4, rel=1e-4)
    # doubling the resolution and the intrinsics leaves the term unchanged
    l2, _ = tto_loss(gt, 2 * K2, gt, 2 * K, (56, 84), cfg)
    assert float(l2) == pytest.approx(float(l1), rel=1e-9)


def test_gradients_finite_near_and_at_identity():
    gt, K = cams(4, seed=7)
    for noise in (0.0, 1e-6, 1e-3):
        q = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).repeat(4, 1)
        q = q + noise * torch.randn(4, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(8))
        q.requires_grad_(True)
        t = (gt[:, :3, 3] + noise).clone().requires_grad_(True)
        pred = make_w2c(quat_to_rotmat(q, validate=False) @ gt[:, :3, :3], t)
        loss, _ = tto_loss(pred, K, gt, K, HW)
        loss.backward()
        assert torch.isfinite(q.grad).all() and torch.isfinite(t.grad).all()
    # coincident camera centres (no baseline): still finite
    same = gt.clone()
    same[:, :3, 3] = 0.0
    t = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
    loss, _ = tto_loss(make_w2c(gt[:, :3, :3], t), K, same, K, HW)
    loss.backward()
    assert torch.isfinite(t.grad).all()


def test_gradcheck_float64():
    gt, K = cams(3, seed=9)
    pred, _ = cams(3, seed=10)
    t = pred[:, :3, 3].clone().requires_grad_(True)
    fK = K[:, 0, 0].clone().requires_grad_(True)

    def f(t, fK):
        Kp = K.clone()
        Kp[:, 0, 0] = fK * 1.05
        return tto_loss(make_w2c(pred[:, :3, :3], t), Kp, gt, K, HW, TTOConfig(lambda_K=1.0))[0]

    assert torch.autograd.gradcheck(f, (t, fK))


def test_bad_inputs():
    gt, K = cams(3)
    with pytest.raises(ValueError, match="at least 2"):
        tto_loss(gt[:1], K[:1], gt[:1], K[:1], HW)
    with pytest.raises(ValueError, match="given"):
        tto_loss(gt, K, gt[:2], K[:2], HW)
