"""Depth and pose metrics on constructed cases with hand-computed answers."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import Sim3, camera_centers, make_w2c, quat_to_rotmat
from voxeltto.metrics import depth_metrics, pose_errors


# ------------------------------------------------------------------------------------------ depth
def _depth_case():
    gt = torch.full((2, 4, 5), 2.0, dtype=torch.float64)
    pred = gt.clone()
    # view 0: two pixels off by +10 % and -3 %, the rest exact
    pred[0, 0, 0] = 2.2
    pred[0, 1, 1] = 1.94
    # view 1: one pixel off by +30 %, one invalid gt pixel with a wild prediction
    pred[1, 2, 2] = 2.6
    gt[1, 3, 4] = 0.0
    pred[1, 3, 4] = 100.0
    return pred, gt


def test_depth_hand_values():
    pred, gt = _depth_case()
    m = depth_metrics(pred, gt, rmse_factor=100.0, per_view=True)
    # view 0: 20 valid px; errors 0.2 and 0.06
    rmse0 = math.sqrt((0.2**2 + 0.06**2) / 20) * 100
    absrel0 = (0.1 + 0.03) / 20
    # view 1: 19 valid px; error 0.6
    rmse1 = math.sqrt(0.6**2 / 19) * 100
    absrel1 = 0.3 / 19
    pv = m["per_view"]
    assert pv["rmse"] == pytest.approx([rmse0, rmse1], abs=1e-9)
    assert pv["abs_rel"] == pytest.approx([absrel0, absrel1], abs=1e-12)
    # ratios: 1.1 fails 1.05 and passes 1.10? 1.1 < 1.10 is false -> fails both; 2/1.94=1.0309 passes
    assert pv["delta_1.05"] == pytest.approx([19 / 20, 18 / 19])
    assert pv["delta_1.10"] == pytest.approx([19 / 20, 18 / 19])
    assert pv["delta_1.25"] == pytest.approx([20 / 20, 18 / 19])
    assert m["rmse"] == pytest.approx((rmse0 + rmse1) / 2)
    assert m["abs_rel"] == pytest.approx((absrel0 + absrel1) / 2)
    assert m["scale"] == 1.0 and m["views"] == 2


def test_depth_mask_and_range():
    pred, gt = _depth_case()
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[0, 0, 0] = mask[0, 1, 1] = mask[1, 2, 2] = False  # hide every error
    m = depth_metrics(pred, gt, mask)
    assert m["rmse"] == 0 and m["abs_rel"] == 0 and m["delta_1.05"] == 1
    # max_depth drops pixels with gt >= max_depth: nothing left
    with pytest.raises(ValueError, match="no valid"):
        depth_metrics(pred, gt, max_depth=1.0)
    # a view with no valid pixels is left out of the mean
    gt2 = gt.clone()
    gt2[1] = float("nan")
    m2 = depth_metrics(pred, gt2, per_view=True)
    assert m2["views"] == 1 and math.isnan(m2["per_view"]["rmse"][1])
    assert m2["abs_rel"] == pytest.approx((0.1 + 0.03) / 20)


def test_depth_scale_policies():
    g = torch.Generator().manual_seed(0)
    gt = 1 + 4 * torch.rand(3, 6, 7, generator=g, dtype=torch.float64)
    pred = gt / 3.0  # right shape, wrong scale
    none = depth_metrics(pred, gt)
    assert none["abs_rel"] == pytest.approx(2 / 3)
    assert none["delta_1.25"] == 0.0
    med = depth_metrics(pred, gt, scale="median")
    assert med["scale"] == pytest.approx(3.0)
    assert med["abs_rel"] < 1e-12 and med["rmse"] < 1e-12 and med["delta_1.05"] == 1.0
    given = depth_metrics(pred, gt, scale=torch.tensor(3.0))
    assert given["abs_rel"] < 1e-12
    half = depth_metrics(pred, gt, scale=1.5)  # pred * 1.5 = gt / 2: AbsRel 0.5 everywhere
    assert half["abs_rel"] == pytest.approx(0.5)
    # median is over pooled valid pixels of all views (even count -> mean of the middle two)
    p = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]], dtype=torch.float64)
    t = torch.tensor([[[10.0, 10.0], [10.0, 30.0]]], dtype=torch.float64)
    assert depth_metrics(p, t, scale="median")["scale"] == pytest.approx(10.0 / 2.5)


def test_depth_bad_input():
    pred, gt = _depth_case()
    bad = pred.clone()
    bad[0, 2, 2] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        depth_metrics(bad, gt)
    with pytest.raises(ValueError, match="differ in shape"):
        depth_metrics(pred[:1], gt)
    with pytest.raises(ValueError, match="scale must be"):
        depth_metrics(pred, gt, scale="mean")
    with pytest.raises(ValueError, match="positive"):
        depth_metrics(pred, gt, scale=-1.0)
    neg = pred.clone()
    neg[0, 3, 3] = -2.0  # a negative prediction fails every delta but is a finite error
    assert depth_metrics(neg, gt, per_view=True)["per_view"]["delta_1.25"][0] == pytest.approx(19 / 20)


# ------------------------------------------------------------------------------------------- pose
def _trajectory(m: int = 6, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(m, 4, generator=g, dtype=torch.float64)
    R = quat_to_rotmat(q)
    t = torch.randn(m, 3, generator=g, dtype=torch.float64) * 2
    return make_w2c(R, t)


def _random_sim3(seed: int = 1) -> Sim3:
    g = torch.Generator().manual_seed(seed)
    R = quat_to_rotmat(torch.randn(4, generator=g, dtype=torch.float64))
    t = torch.tensor([3.0, -1.0, 0.5], dtype=torch.float64)
    return Sim3(torch.tensor(2.7, dtype=torch.float64), R, t)


@pytest.mark.parametrize("align", ["umeyama", "umeyama_axes", "first_camera"])
def test_pose_zero_after_sim3(align):
    gt = _trajectory()
    pred = _random_sim3().apply_w2c(gt)  # same trajectory in another similarity frame
    e = pose_errors(pred, gt, align=align)
    assert e["rot_err_deg"]["max"] < 1e-6
    assert e["trans_err"]["max"] < 1e-9
    assert e["scale"] == pytest.approx(1 / 2.7)
    # without alignment the errors are large
    raw = pose_errors(pred, gt, align="none")
    assert raw["rot_err_deg"]["max"] > 1.0 and raw["trans_err"]["max"] > 0.5


def test_pose_hand_values():
    gt = _trajectory(5)
    pred = gt.clone()
    # camera 3: rotated 10 degrees about its own optical axis, centre kept
    a = math.radians(10.0)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
                      dtype=torch.float64)
    c3 = camera_centers(gt[3:4])[0]
    R3 = Rz @ gt[3, :3, :3]
    pred[3] = make_w2c(R3, -R3 @ c3)
    # camera 1: centre moved by (0.3, 0, 0.4) in world, rotation kept
    c1 = camera_centers(gt[1:2])[0] + torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64)
    pred[1] = make_w2c(gt[1, :3, :3], -gt[1, :3, :3] @ c1)
    e = pose_errors(Cameras(pred, torch.eye(3).repeat(5, 1, 1).double(), 8, 8), gt, align="none")
    assert e["rot_err_deg_per_view"] == pytest.approx([0, 0, 0, 10.0, 0], abs=1e-9)
    assert e["trans_err_per_view"] == pytest.approx([0, 0.5, 0, 0, 0], abs=1e-12)
    assert e["rot_err_deg"]["mean"] == pytest.approx(2.0) and e["rot_err_deg"]["max"] == pytest.approx(10.0)
    assert e["trans_err"]["mean"] == pytest.approx(0.1) and e["trans_err"]["max"] == pytest.approx(0.5)
    # first-camera alignment of a pure rotation about its own centre (camera 3 != first) keeps 10 deg
    e1 = pose_errors(torch.cat([gt[:3], pred[3:4], gt[4:]]), gt, align="first_camera")
    assert e1["rot_err_deg"]["max"] == pytest.approx(10.0, abs=1e-9) and e1["trans_err"]["max"] < 1e-12


def test_pose_first_camera_scale_and_units():
    gt = _trajectory(4)
    sim = _random_sim3(3)
    pred = sim.apply_w2c(gt)
    e = pose_errors(pred, gt, align="first_camera")
    assert e["trans_err"]["max"] < 1e-9
    # translation errors are in ground-truth units: a 2x larger gt world doubles them
    noisy = pred.clone()
    noisy[2, :3, 3] += 0.2
    big = Sim3(torch.tensor(2.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
               torch.zeros(3, dtype=torch.float64))
    e1 = pose_errors(noisy, gt, align="first_camera")["trans_err"]["mean"]
    e2 = pose_errors(noisy, big.apply_w2c(gt), align="first_camera")["trans_err"]["mean"]
    assert e1 > 1e-3 and e2 == pytest.approx(2 * e1)
    with pytest.raises(ValueError, match=">= 3 views"):
        pose_errors(pred[:2], gt[:2], align="umeyama")
    with pytest.raises(ValueError, match="view counts differ"):
        pose_errors(pred[:3], gt, align="first_camera")
    bad = pred.clone()
    bad[0, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        pose_errors(bad, gt)
    with pytest.raises(ValueError, match="align must be"):
        pose_errors(pred, gt, align="icp")


def _looking(centres: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """w2c of cameras at ``centres`` looking at ``targets`` (OpenCV axes, world up -y)."""
    from voxeltto.core import look_at_w2c

    return look_at_w2c(centres, targets).double()


def _degenerate_trajectories():
    n = 8
    a = torch.linspace(0, 1.5 * math.pi, n, dtype=torch.float64)
    orbit_c = torch.stack([3 * torch.cos(a), torch.zeros(n, dtype=torch.float64), 3 * torch.sin(a)], -1)
    orbit = _looking(orbit_c, torch.zeros(n, 3, dtype=torch.float64))  # planar: centres in y = 0
    z = torch.linspace(0, 4, n, dtype=torch.float64)
    walk_c = torch.stack([torch.zeros(n), torch.zeros(n), z], -1).double()
    look = walk_c + torch.stack([torch.sin(0.3 * z), 0.1 * torch.cos(z), torch.ones(n)], -1)
    walk = _looking(walk_c, look)  # collinear: a forward walk looking around
    return {"planar": orbit, "collinear": walk}


@pytest.mark.parametrize("kind", ["planar", "collinear"])
def test_umeyama_on_degenerate_trajectories_uses_the_camera_axes(kind):
    # issue 18: on orbits and walks the centres alone leave the rotation free (about the line) or
    # ill-posed; the fit then matches the cameras' axes too and says so
    from voxeltto.core.geometry import rotation_angle_deg, umeyama
    from voxeltto.metrics.pose import _umeyama_poses, degeneracy

    gt = _degenerate_trajectories()[kind]
    assert degeneracy(gt) == kind
    pred = _random_sim3(5).apply_w2c(gt)
    g = torch.Generator().manual_seed(1)
    pred[:, :3, 3] += 1e-3 * torch.randn(len(pred), 3, generator=g, dtype=torch.float64)  # centre noise
    e = pose_errors(pred, gt, align="umeyama")
    assert kind in e["align_note"] and "axes" in e["align_note"]
    assert e["rot_err_deg"]["max"] < 0.5, e["rot_err_deg"]
    assert e["scale"] == pytest.approx(1 / 2.7, rel=1e-2)
    if kind == "collinear":
        # the centres-only fit turns the whole trajectory about the walking line
        sim = umeyama(camera_centers(pred), camera_centers(gt), with_scale=True)
        old = rotation_angle_deg(sim.apply_w2c(pred)[:, :3, :3], gt[:, :3, :3])
        assert float(old.max()) > 5.0
    # a well-spread trajectory keeps the plain centre fit (evo's)
    assert _umeyama_poses(_random_sim3().apply_w2c(_trajectory()), _trajectory())[1] == "centres"


def test_pose_aware_umeyama_keeps_cameras_that_centres_alone_turn_around():
    # a forward walk with a little sideways wander (not degenerate by the 1e-2 test), the cameras
    # looking along the walk; the prediction has the same orientations, but its centres wander
    # the other way (noise mirrored about the walk's line): on the centres alone a rotation of 180
    # degrees about the line fits them exactly and turns every camera around
    g = torch.Generator().manual_seed(5)
    n = 8
    x = torch.linspace(0.0, 2.0, n, dtype=torch.float64)
    wander = 0.08 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    c_gt = torch.stack([x, wander[:, 0], wander[:, 1]], -1)
    c_pred = torch.stack([x, -wander[:, 0], -wander[:, 1]], -1)
    yaw = 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
    q = torch.stack([torch.cos(yaw / 2), torch.zeros(n, dtype=torch.float64), torch.sin(yaw / 2),
                     torch.zeros(n, dtype=torch.float64)], -1)
    R = quat_to_rotmat(q)  # camera z along the walk, give or take a little yaw

    def w2c(c):
        return make_w2c(R, -(R @ c[..., None])[..., 0])

    from voxeltto.metrics.pose import degeneracy

    assert degeneracy(w2c(c_gt)) is None  # the paper's alignment uses the centres alone here
    centres = pose_errors(w2c(c_pred), w2c(c_gt), align="umeyama")
    axes = pose_errors(w2c(c_pred), w2c(c_gt), align="umeyama_axes")
    assert centres["align_note"] == "centres" and centres["rot_err_deg"]["mean"] > 170.0
    assert axes["align_note"] == "centres + camera axes (always)" and axes["rot_err_deg"]["max"] < 15.0
    assert axes["trans_err"]["mean"] < 0.2
