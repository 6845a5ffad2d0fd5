"""TTO end to end on a tiny random-weight DA3: errors fall >= 5x in 50 steps, disabling the
adapters gives back the frozen model, subsets of views, skips, and the user-frame mapping puts
known points on the right pixels of a held-back camera."""

from __future__ import annotations

import math

import pytest
import torch

from test_vfm_units import random_net
from voxeltto.core.cameras import Cameras, intrinsics_matrix
from voxeltto.core.geometry import Sim3, backproject_depth, make_w2c, quat_to_rotmat
from voxeltto.tto import TTOConfig, run_tto
from voxeltto.tto.loop import align_to_user
from voxeltto.vfm.lora import disable_lora, enable_lora
from voxeltto.vfm.net import VFMOutput

H, W = 28, 42


def orbit(n: int, radius: float = 3.0, arc: float = 0.8, f: float = 40.0) -> Cameras:
    """Cameras on an arc around the origin, looking at it (OpenCV axes)."""
    ang = torch.linspace(-arc / 2, arc / 2, n)
    centres = torch.stack([radius * torch.sin(ang), 0.2 * torch.cos(3 * ang), -radius * torch.cos(ang)], -1)
    w2cs = []
    for c in centres:
        z = -c / c.norm()
        x = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0]), z)
        x = x / x.norm()
        y = torch.linalg.cross(z, x)
        R = torch.stack([x, y, z])
        w2cs.append(make_w2c(R, -R @ c))
    K = intrinsics_matrix(torch.full((n,), f), torch.full((n,), f), torch.full((n,), W / 2),
                          torch.full((n,), H / 2))
    return Cameras(torch.stack(w2cs), K, H, W)


def tto_net():
    net = random_net(seed=0)
    with torch.no_grad():  # a live (positive) field of view so the intrinsics term has gradients too
        net.cam_dec.fc_fov[0].bias.fill_(1.0)
    return net


def images(n, seed=1):
    return torch.rand(n, 3, H, W, generator=torch.Generator().manual_seed(seed))


def test_tto_reduces_pose_errors_5x_and_disable_restores_frozen():
    net = tto_net()
    n = 4
    x = images(n)
    with torch.no_grad():
        frozen = net(_norm(x), ref_view_strategy="first")
    R_user = quat_to_rotmat(torch.tensor([0.9, 0.2, -0.3, 0.1]))
    user = Sim3(torch.tensor(7.0), R_user, torch.tensor([5.0, -2, 1]))
    cams = orbit(n)
    cams = Cameras(user.apply_w2c(cams.w2c), cams.K, H, W)  # arbitrary user frame and units
    res = run_tto(net, x, cams, cfg=TTOConfig.preset("test"))
    rot0, tr0 = res.history[0]["rot_err_deg"], res.history[0]["trans_err"]
    rot1, tr1 = (float(e.mean()) for e in res.final_errors)
    print(f"TTO 50 steps: rot {rot0:.2f} -> {rot1:.3f} deg, trans {tr0:.3f} -> {tr1:.4f}")
    assert rot0 > 5.0 and tr0 > 0.1  # the random net starts far off
    assert rot1 <= rot0 / 5 and tr1 <= tr0 / 5
    assert len(res.history) == 50 and res.history[-1]["loss"] < res.history[0]["loss"]
    # the returned cameras are in the user's frame: close to the given ones
    c_err = (res.cameras_user.centers - cams.centers).norm(dim=-1).max()
    assert float(c_err) < 0.2 * 7.0 * 3.0
    # adapters off again: exactly the frozen model
    disable_lora(net)
    with torch.no_grad():
        again = net(_norm(x), ref_view_strategy="first")
    for a, b in [(again.depth, frozen.depth), (again.extrinsics, frozen.extrinsics), (again.ray, frozen.ray)]:
        assert torch.equal(a, b)
    enable_lora(net)
    with torch.no_grad():
        assert not torch.equal(net(_norm(x), ref_view_strategy="first").extrinsics, frozen.extrinsics)


def _norm(x):
    from voxeltto.vfm.preprocess import imagenet_normalize

    return imagenet_normalize(x)[None]


def test_subset_of_views_supervises_the_rest_are_predicted():
    net = tto_net()
    x = images(4, seed=2)
    cams = orbit(4)
    ids = [0, 2, 3]
    res = run_tto(net, x, cams[ids], view_ids=ids, cfg=TTOConfig(steps=5, lr=1e-2, progress=False))
    assert res.view_ids == ids and len(res.history) == 5 and res.skipped is None
    assert len(res.cameras_user) == 4 and res.depth_user.shape == (4, H, W)
    with pytest.raises(ValueError, match="view ids"):
        run_tto(net, x, cams[[0, 1]], view_ids=[0, 0])
    with pytest.raises(ValueError, match="2 view ids"):
        run_tto(net, x, cams, view_ids=[0, 1])


def test_skips_with_a_message(caplog):
    net = tto_net()
    with caplog.at_level("WARNING", logger="voxeltto.tto"):
        one = run_tto(net, images(1), orbit(1), cfg=TTOConfig(progress=False))
        none = run_tto(net, images(3), None, cfg=TTOConfig(progress=False))
        single_cam = run_tto(net, images(3), orbit(3)[[1]], view_ids=[1], cfg=TTOConfig(progress=False))
    assert "single view" in one.skipped
    assert "at least 2" in none.skipped and "at least 2" in single_cam.skipped
    assert sum("TTO skipped" in r.message for r in caplog.records) == 3
    assert one.history == [] and none.depth_user.shape == (3, H, W)


def test_user_frame_mapping_puts_points_on_the_right_pixels():
    """A perfect prediction in DA3's gauge (view 0 = identity, arbitrary scale) of a known scene,
    aligned to 3 given cameras, must reproject into a 4th, held-back user camera exactly where
    the true scene points project."""
    n = 4
    gt = orbit(n, arc=1.0)
    R_user = quat_to_rotmat(torch.tensor([0.7, -0.1, 0.4, 0.2]))
    user = Sim3(torch.tensor(4.0), R_user, torch.tensor([1.0, 2, -3]))
    gt_user = Cameras(user.apply_w2c(gt.w2c), gt.K, H, W)
    # scene: a sphere of radius 1 at the origin (base frame); depth of every pixel by ray casting
    o, d = gt.rays()
    b = (o * d).sum(-1)
    disc = b * b - ((o * o).sum(-1) - 1.0)
    t = -b - torch.sqrt(disc.clamp_min(0))
    pts = o + t[..., None] * d
    z = gt.world_to_camera(pts.reshape(n, -1, 3))[..., 2].reshape(n, H, W)
    hit = disc > 0
    depth = torch.where(hit, z, torch.full_like(z, 10.0))
    # DA3-style prediction: world = view 0, scale 0.3 of the base frame
    to_da3 = Sim3(torch.tensor(0.3), gt.w2c[0, :3, :3], 0.3 * gt.w2c[0, :3, 3])
    pred_w2c = to_da3.apply_w2c(gt.w2c)
    out = VFMOutput(depth=(0.3 * depth)[None], depth_conf=torch.ones(1, n, H, W),
                    extrinsics=pred_w2c[None, :, :3], intrinsics=gt.K[None], pose_enc=torch.zeros(1, n, 9),
                    ray=torch.zeros(1, n, 1, 1, 6),
                    ray_conf=torch.ones(1, n, 1, 1), feats=[], patch_hw=(2, 3))
    ids = [0, 1, 2]  # view 3 is held back
    res = align_to_user(out, ids, gt_user[ids])
    # 3D points of the held-back view's own pixels, from the aligned prediction in user units
    X = backproject_depth(res.depth_user[3:], res.cameras_user.K[3:], res.cameras_user.w2c[3:])[0]
    uv, zc = gt_user[[3]].project(X[hit[3]].reshape(-1, 3))
    ys, xs = torch.nonzero(hit[3], as_tuple=True)
    want = torch.stack([xs + 0.5, ys + 0.5], -1).float()
    assert hit[3].sum() > 50
    torch.testing.assert_close(uv[0], want, atol=1e-3, rtol=0)
    # and the true sphere points (user frame) land where the prediction puts them in view 0
    X0 = backproject_depth(res.depth_user[:1], res.cameras_user.K[:1], res.cameras_user.w2c[:1])[0][hit[0]]
    true0 = user.apply_points(pts[0][hit[0]])
    torch.testing.assert_close(X0, true0, atol=1e-3 * 4, rtol=1e-4)
    assert math.isclose(float(res.pred_to_user.s), 4.0 / 0.3, rel_tol=1e-5)


def test_held_back_camera_renders_the_scene_in_place():
    """Same known scene through the real voxel head (tiny VoxelTTO preset, random head) and the
    renderer: the held-back user camera sees the sphere where it truly is."""
    from dataclasses import replace

    from voxeltto.model import VoxelTTO
    from voxeltto.render import render
    from voxeltto.tto.loop import gaussians_after_tto
    from voxeltto.vfm.preprocess import imagenet_normalize

    torch.manual_seed(0)
    n = 4
    gt = orbit(n, arc=1.0)
    R_user = quat_to_rotmat(torch.tensor([0.7, -0.1, 0.4, 0.2]))
    user = Sim3(torch.tensor(4.0), R_user, torch.tensor([1.0, 2, -3]))
    gt_user = Cameras(user.apply_w2c(gt.w2c), gt.K, H, W)
    o, d = gt.rays()
    b = (o * d).sum(-1)
    disc = b * b - ((o * o).sum(-1) - 1.0)
    pts = o + (-b - torch.sqrt(disc.clamp_min(0)))[..., None] * d
    z = gt.world_to_camera(pts.reshape(n, -1, 3))[..., 2].reshape(n, H, W)
    hit = disc > 0
    depth = torch.where(hit, z, torch.zeros_like(z))  # misses are not lifted
    model = VoxelTTO.from_preset("tiny").eval()
    imgs = torch.rand(n, 3, H, W, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        out = model.vfm(imagenet_normalize(imgs)[None], ref_view_strategy="first")
    to_da3 = Sim3(torch.tensor(0.3), gt.w2c[0, :3, :3], 0.3 * gt.w2c[0, :3, 3])
    out = replace(out, depth=(0.3 * depth)[None], extrinsics=to_da3.apply_w2c(gt.w2c)[None, :, :3],
                  intrinsics=gt.K[None])
    res = align_to_user(out, [0, 1, 2], gt_user[[0, 1, 2]])
    with torch.no_grad():
        g, _ = gaussians_after_tto(model, imgs, res)
        r = render(g, gt_user[[3]], mode="R")
        wrong = render(g, Cameras(gt.w2c[[3]], gt.K[[3]], H, W), mode="R")  # base frame, not user's
    seen = r.alpha[0] > 0.5
    iou = float((seen & hit[3]).sum() / (seen | hit[3]).sum())
    iou_wrong = float(((wrong.alpha[0] > 0.5) & hit[3]).sum() / ((wrong.alpha[0] > 0.5) | hit[3]).sum())
    rel = ((r.depth[0] - 4.0 * z[3]).abs() / (4.0 * z[3]))[hit[3] & seen]
    print(f"held-back view: IoU {iou:.3f} (wrong frame {iou_wrong:.3f}), "
          f"median depth error {float(rel.median()):.3%}")
    assert iou > 0.75 and iou_wrong < 0.3
    assert float(rel.median()) < 0.05


def test_optimize_with_the_assembled_model():
    from voxeltto.model import VoxelTTO
    from voxeltto.tto.loop import optimize

    model = VoxelTTO.from_preset("tiny").eval()
    cams = orbit(3)
    g, cams_user, res = optimize(model, images(3, seed=5), cams, cfg=TTOConfig(steps=3, progress=False))
    assert res.skipped is None and len(res.history) == 3 and len(cams_user) == 3
    assert g.means.shape[0] > 0 and torch.isfinite(g.means).all()
    # model parameters untouched (only the separate adapters trained)
    assert not any(p.requires_grad for p in model.vfm.parameters())


def test_gradient_init_with_fixed_a_fits_only_b():
    """lora_init="gradient", train_A=False: A is the first gradient's subspace and stays there, the
    B are fitted. (On this random net it is no faster than a random, trained A; on the bundled
    weights it is: tests/test_tto_bundled.py.)"""
    net = tto_net()
    x = images(4)
    cfg = TTOConfig(steps=10, lr=1e-2, progress=False, lora_init="gradient", train_A=False)
    res = run_tto(net, x, orbit(4), cfg=cfg)
    rot0, rot1 = res.history[0]["rot_err_deg"], float(res.final_errors[0].mean())
    assert rot1 < rot0 / 3
    for m in res.adapters.layers.values():
        assert not m.A.requires_grad and m.B_q.requires_grad
        assert torch.allclose(m.A @ m.A.t(), torch.eye(m.rank), atol=1e-5)  # still as initialised
        assert float(m.B_v.detach().abs().max()) > 0
    with pytest.raises(Exception, match="lora_init"):
        TTOConfig(lora_init="pissa")
