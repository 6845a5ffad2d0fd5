"""The depth-scale fit to given cameras (tto.scale), the geodesic rotation loss, and the lift
inputs TTO hands to the voxel head (given cameras + fitted scale)."""

from __future__ import annotations

import pytest
import torch

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import quat_to_rotmat, rotation_angle
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.tto import TTOConfig, run_tto
from voxeltto.tto.losses import rotation_angle_loss, tto_loss
from voxeltto.tto.scale import depth_consistency_cost, fit_depth_scale, fit_view_scales


@pytest.fixture(scope="module")
def room():
    """8 ray-cast views of a procedural room (exact depth), 42 x 56."""
    scene = make_scene(1234, "room")
    cams = make_trajectory(scene, 8, "video", 42, 56, seed=1234)
    return render_views(scene, cams)


@pytest.mark.parametrize(("terms", "tol"), [("rgb", 0.04), ("rgb+depth", 0.04), ("depth", 0.12)])
def test_fit_recovers_a_known_scale(room, terms, tol):
    """Exact depth at a wrong scale: the vote finds the factor (the depth term alone is the
    blunter one: its per-pixel curves are shallow on planes, hence the wider tolerance)."""
    wd = 0.0 if terms == "rgb" else 1.0
    wr = 0.0 if terms == "depth" else 1.0
    for true in (0.4, 2.5):  # depth given at 1/true of its real size
        k, info = fit_depth_scale(room.depths / true, room.cameras, images=room.images, w_depth=wd,
                                  w_rgb=wr, span=8.0, pixels=1024)
        assert info["used"], info
        assert k == pytest.approx(true, rel=tol), (terms, true, k)
        assert info["cost"] < info["cost_init"] and info["votes"] >= 32


def test_cost_is_lowest_at_the_true_scale(room):
    ks = torch.tensor([0.5, 0.8, 1.0, 1.25, 2.0])
    for wd, wr in ((1.0, 0.0), (0.0, 1.0)):
        c = depth_consistency_cost(room.depths, room.cameras, ks, images=room.images, w_depth=wd, w_rgb=wr,
                                   pixels=1024)
        # lowest at the truth and rising on both sides (the floor is occlusion / out-of-view)
        assert c[0] > c[1] > c[2] < c[3] < c[4], c


def test_no_baseline_keeps_the_initial_scale(room):
    w2c = room.cameras.w2c.clone()
    R = w2c[:, :3, :3]
    w2c[:, :3, 3] = -(R @ torch.tensor([0.3, 1.5, -0.2]))  # every centre at one point
    cams = Cameras(w2c, room.cameras.K, room.height, room.width)
    k, info = fit_depth_scale(room.depths, cams, init=1.7, images=room.images)
    assert k == 1.7 and not info["used"] and info["reason"] == "no baseline"


def test_fit_rejects_bad_input(room):
    with pytest.raises(ValueError, match="init"):
        fit_depth_scale(room.depths, room.cameras, init=0.0)
    with pytest.raises(ValueError, match="span"):
        fit_depth_scale(room.depths, room.cameras, span=1.0)
    with pytest.raises(ValueError, match="cameras"):
        depth_consistency_cost(room.depths, room.cameras[:3], torch.tensor([1.0]))
    with pytest.raises(ValueError, match="positive"):
        depth_consistency_cost(room.depths, room.cameras, torch.tensor([-1.0]))


def _rots(n, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q[:, 1:] *= scale
    return quat_to_rotmat(q)


def test_rotation_angle_loss_is_the_geodesic_angle():
    A, B = _rots(16, 0), _rots(16, 1)
    want = rotation_angle(A.transpose(-1, -2) @ B).mean()
    assert float(rotation_angle_loss(A, B)) == pytest.approx(float(want), abs=1e-9)
    near = _rots(16, 2, scale=1e-4)  # tiny angles: accurate, not swamped by the eps
    want_near = float(rotation_angle(near).mean())
    assert float(rotation_angle_loss(A, A @ near)) == pytest.approx(want_near, rel=1e-6)


def test_rotation_angle_loss_gradients():
    A = _rots(4, 3).requires_grad_(True)
    B = _rots(4, 4)
    assert torch.autograd.gradcheck(rotation_angle_loss, (A, B))
    same = _rots(3, 5).requires_grad_(True)
    rotation_angle_loss(same, same.detach()).backward()
    assert torch.isfinite(same.grad).all()


def test_angle_loss_gradient_does_not_fade_near_agreement():
    """The reason for the default: at 1 degree the chordal loss's gradient is ~57x weaker."""
    from voxeltto.core.geometry import make_w2c

    def grads(kind):
        out = []
        for deg in (1.0, 30.0):
            a = torch.tensor(deg * torch.pi / 180, dtype=torch.float64, requires_grad=True)
            R = torch.stack([torch.stack([torch.cos(a), -torch.sin(a), a * 0]),
                             torch.stack([torch.sin(a), torch.cos(a), a * 0]),
                             torch.stack([a * 0, a * 0, a * 0 + 1])])
            eye = torch.eye(3, dtype=torch.float64)
            pred = torch.stack([make_w2c(eye, torch.zeros(3, dtype=torch.float64)),
                                make_w2c(R, torch.tensor([1.0, 0, 0], dtype=torch.float64))])
            gt = torch.stack([make_w2c(eye, torch.zeros(3, dtype=torch.float64)),
                              make_w2c(eye, torch.tensor([1.0, 0, 0], dtype=torch.float64))])
            loss, _ = tto_loss(pred, None, gt, None, (10, 10), TTOConfig(rot_loss=kind, w_t=0.0))
            (g,) = torch.autograd.grad(loss, a)
            out.append(abs(float(g)))
        return out

    ang, cho = grads("angle"), grads("chordal")
    assert ang[0] == pytest.approx(ang[1], rel=0.05)  # constant slope
    assert cho[0] < 0.05 * cho[1]  # fades with the angle


def test_lift_inputs_use_the_given_cameras_and_a_fitted_scale(room):
    """Through the real TTO on a tiny random VFM: with lift_cameras="given" the head lifts the
    given cameras exactly, the predicted ones still carry the pose error, and the fitted depth
    scale is the one the consistency fit picks on that depth (not the trajectory alignment's)."""
    from voxeltto.model import VoxelTTOConfig
    from voxeltto.vfm import DA3Net

    torch.manual_seed(0)
    net = DA3Net(VoxelTTOConfig.preset("tiny").vfm)
    v = room.select(list(range(4)))
    cfg = TTOConfig(steps=2, lr=1e-2, progress=False)
    res = run_tto(net, v.images, v.cameras, cfg=cfg)
    cams, depth = res.lift_inputs()
    assert torch.allclose(cams.w2c, v.cameras.w2c, atol=1e-6)
    assert torch.allclose(cams.K, v.cameras.K)
    assert not torch.allclose(res.cameras_user.w2c, v.cameras.w2c, atol=1e-3)
    k = float(res.scale_fit["scale"])
    per_view = torch.tensor(res.scale_fit["per_view"]["scales"]) if "per_view" in res.scale_fit else 1.0
    assert torch.allclose(depth, res.depth_user * k * torch.as_tensor(per_view).reshape(-1, 1, 1).float(),
                          rtol=1e-4)
    res_p = run_tto(net, v.images, v.cameras, cfg=cfg.replace(lift_cameras="predicted", scale_fit="none"))
    cams_p, depth_p = res_p.lift_inputs()
    assert torch.allclose(cams_p.w2c, res_p.cameras_user.w2c) and torch.equal(depth_p, res_p.depth_user)


def test_textureless_images_do_not_vote(room):
    """A flat grey room has no parallax to measure in colour: the fit keeps its initial scale."""
    grey = torch.full_like(room.images, 0.5)
    k, info = fit_depth_scale(room.depths * 3.0, room.cameras, init=0.9, images=grey, w_depth=0.0)
    assert k == 0.9 and not info["used"] and "clear optimum" in info["reason"]


def test_vote_tolerates_an_imperfect_depth_shape(room):
    """Per-view scale errors of up to 15 % and a smooth warp (what a weak VFM gives): the colour
    vote still lands near the scale that best fits the truth."""
    g = torch.Generator().manual_seed(3)
    V, H, W = room.depths.shape
    per_view = torch.exp(0.15 * (2 * torch.rand(V, 1, 1, generator=g) - 1))
    yy = torch.linspace(-1, 1, H)[:, None]
    xx = torch.linspace(-1, 1, W)[None]
    warp = torch.exp(0.08 * torch.sin(2.0 * xx + 1.0) * torch.cos(1.5 * yy))
    bad = room.depths * per_view * warp / 2.0
    m = torch.isfinite(room.depths)
    best = float((room.depths[m] / bad[m]).median())  # ~2
    k, info = fit_depth_scale(bad, room.cameras, images=room.images, w_depth=0.0)
    assert info["used"] and k == pytest.approx(best, rel=0.1), (k, best)


def test_keep_best_ends_on_the_lowest_loss(room):
    """At a step size that makes Adam overshoot, TTO returns the adapters of the lowest loss seen."""
    from voxeltto.model import VoxelTTOConfig
    from voxeltto.tto.align import to_homogeneous
    from voxeltto.vfm import DA3Net

    torch.manual_seed(0)
    net = DA3Net(VoxelTTOConfig.preset("tiny").vfm)
    v = room.select(list(range(4)))

    def final_loss(res):
        cams = res.output.cameras(0)
        loss, _ = tto_loss(to_homogeneous(cams.w2c), cams.K, v.cameras.w2c, v.cameras.K, (v.height, v.width))
        return float(loss)

    cfg = TTOConfig(steps=8, lr=0.5, progress=False, scale_fit="none")
    best = run_tto(net, v.images, v.cameras, cfg=cfg)
    last = run_tto(net, v.images, v.cameras, cfg=cfg.replace(keep_best=False))
    lowest = min(r["loss"] for r in best.history)
    assert final_loss(best) <= lowest + 1e-5
    assert final_loss(last) > lowest  # the overshoot this guards against


def test_view_scales_recover_per_view_errors(room):
    """Exact depth with a known factor per view: each view's own votes undo it."""
    err = torch.tensor([1.0, 1.25, 0.8, 1.1, 0.9, 1.3, 0.75, 1.0])
    k, info = fit_view_scales(room.depths * err[:, None, None], room.cameras, images=room.images)
    assert min(info["votes"]) >= 32, info
    assert torch.allclose(k * err.double(), torch.ones(8, dtype=torch.float64), rtol=0.04), k * err
    with pytest.raises(ValueError, match="span"):
        fit_view_scales(room.depths, room.cameras, span=0.5)


def test_many_views_compare_a_bounded_spread_of_partners():
    from voxeltto.tto import scale as sc

    c = torch.tensor([[float(i), 0.0, 0.0] for i in range(20)], dtype=torch.float64)
    p = sc._partners(c, 5, sc.MAX_PARTNERS)
    assert len(p) == sc.MAX_PARTNERS and 5 not in p and len(set(p)) == len(p)
    assert 4 in p or 6 in p  # the nearest
    assert 19 in p  # the farthest (most parallax)
    assert sc._partners(c[:4], 1, sc.MAX_PARTNERS) == [0, 2, 3]
