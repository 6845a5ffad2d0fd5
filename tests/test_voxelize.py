"""Lift + voxelize: exact hand-built aggregates, float64 gradcheck, determinism, chunk invariance."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.core.cameras import Cameras, intrinsics_matrix
from voxeltto.core.geometry import make_w2c, quat_to_rotmat
from voxeltto.head.lift import PointCloud, confidence_to_weight, lift_points, percentile_mask
from voxeltto.head.voxelize import VoxelAccumulator, decode_keys, lift_and_voxelize, voxel_keys, voxelize


def _cloud(p, a, f, w, dtype=torch.float64):
    t = lambda x: torch.tensor(x, dtype=dtype)  # noqa: E731
    return PointCloud(t(p), t(a), t(f), t(w))


def test_hand_built_weighted_means_and_min_conf():
    vs = 0.5
    # voxel (0,0,0): two points, weights 1 and 3; voxel (1,0,-1): one point; voxel (0,0,0) again later
    p = [[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [0.7, 0.2, -0.3], [0.45, 0.05, 0.05]]
    a = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.2, 0.4, 0.6], [0.0, 0.0, 1.0]]
    f = [[2.0], [6.0], [-1.0], [10.0]]
    w = [1.0, 3.0, 0.5, 0.25]
    v = voxelize(_cloud(p, a, f, w), vs)
    assert v.coords.tolist() == [[0, 0, 0], [1, 0, -1]]
    assert v.counts.tolist() == [3, 1]
    W = 1.0 + 3.0 + 0.25
    x0 = [(0.1 * 1 + 0.3 * 3 + 0.45 * 0.25) / W, (0.1 + 0.6 + 0.0125) / W, (0.1 + 1.2 + 0.0125) / W]
    torch.testing.assert_close(v.centers[0], torch.tensor(x0, dtype=torch.float64), rtol=0, atol=1e-15)
    # the weighted centre is off the voxel centre (0.25, 0.25, 0.25)
    assert (v.centers[0] - 0.25).abs().max() > 0.05
    torch.testing.assert_close(v.centers[1], torch.tensor([0.7, 0.2, -0.3], dtype=torch.float64))
    torch.testing.assert_close(v.colors[0], torch.tensor([1 / W, 3 / W, 0.25 / W], dtype=torch.float64))
    torch.testing.assert_close(v.colors[1], torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64))
    torch.testing.assert_close(v.feats[:, 0], torch.tensor([(2 + 18 + 2.5) / W, -1.0], dtype=torch.float64))
    assert v.conf.tolist() == [0.25, 0.5]
    torch.testing.assert_close(v.weight_sum, torch.tensor([W, 0.5], dtype=torch.float64))


def test_negative_coordinates_and_key_roundtrip():
    c = torch.tensor([[-5, 3, 0], [0, -1, -1], [2**20 - 1, -(2**20), 7]])
    torch.testing.assert_close(decode_keys(voxel_keys(c)), c)
    k = voxel_keys(torch.tensor([[0, 0, 1], [0, 1, 0], [1, 0, 0], [-1, 5, 5]]))
    assert torch.argsort(k).tolist() == [3, 0, 1, 2]  # lexicographic (x, y, z)
    with pytest.raises(ValueError, match="out of range"):
        voxel_keys(torch.tensor([[2**20, 0, 0]]))


def test_gradcheck_float64_all_inputs():
    g = torch.Generator().manual_seed(0)
    P = 12
    p = (torch.rand(P, 3, generator=g, dtype=torch.float64) * 0.9 + 0.05).requires_grad_()
    a = torch.rand(P, 3, generator=g, dtype=torch.float64, requires_grad=True)
    f = torch.randn(P, 2, generator=g, dtype=torch.float64, requires_grad=True)
    w = (torch.rand(P, generator=g, dtype=torch.float64) * 0.9 + 0.1).requires_grad_()

    def fn(p, a, f, w):
        v = voxelize(PointCloud(p, a, f, w), 0.5)
        return v.centers, v.colors, v.feats, v.conf

    assert len(voxelize(PointCloud(p, a, f, w), 0.5)) > 2  # several multi-point voxels
    assert torch.autograd.gradcheck(fn, (p, a, f, w))
    # chunked accumulation is differentiable as well
    def fn2(p, a, f, w):
        acc = VoxelAccumulator(0.5)
        acc.add(PointCloud(p[:5], a[:5], f[:5], w[:5]))
        acc.add(PointCloud(p[5:], a[5:], f[5:], w[5:]))
        v = acc.result()
        return v.centers, v.feats, v.conf

    assert torch.autograd.gradcheck(fn2, (p, a, f, w))


def _scene(n=5, h=12, w=16, c=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    ang = torch.linspace(0, 0.6, n)
    Rs, ts = [], []
    for t in ang:
        q = torch.tensor([math.cos(t / 2), 0.0, math.sin(t / 2), 0.0])
        Rs.append(quat_to_rotmat(q))
        ts.append(torch.tensor([-float(t), 0.05 * float(t), 0.0]))
    K = intrinsics_matrix(torch.full((n,), 14.0), torch.full((n,), 14.0), torch.full((n,), w / 2),
                          torch.full((n,), h / 2))
    cams = Cameras(make_w2c(torch.stack(Rs), torch.stack(ts)), K, h, w)
    depth = 1.0 + torch.rand(n, h, w, generator=g)
    conf = 1.0 + torch.rand(n, h, w, generator=g).mul(4).exp()
    images = torch.rand(n, 3, h, w, generator=g)
    feats = torch.randn(n, c, h, w, generator=g)
    return depth, conf, images, feats, cams


def test_chunk_invariance_and_determinism():
    depth, conf, images, feats, cams = _scene()
    runs = [lift_and_voxelize(depth, conf, images, feats, cams, 0.05, chunk_views=c) for c in (1, 2, 3, 5, 5)]
    ref = runs[-1]
    assert 50 < len(ref) < depth.numel()  # voxels do merge pixels
    for v in runs[:-1]:
        assert torch.equal(v.coords, ref.coords)
        assert torch.equal(v.counts, ref.counts)
        for name in ("centers", "colors", "feats", "conf", "weight_sum"):
            assert torch.equal(getattr(v, name), getattr(ref, name)), name


def test_lift_matches_projection_and_filters():
    depth, conf, images, feats, cams = _scene(n=2)
    depth[0, 0, 0] = float("nan")
    depth[1, 3, 4] = -1.0
    cloud = lift_points(depth, conf, images, feats, cams)
    assert len(cloud) == depth.numel() - 2
    uv, z = cams[[1]].project(cloud.points[-10:])
    ys, xs = torch.meshgrid(torch.arange(12) + 0.5, torch.arange(16) + 0.5, indexing="ij")
    torch.testing.assert_close(uv[0, :, 0], xs.reshape(-1)[-10:], atol=1e-4, rtol=0)
    torch.testing.assert_close(uv[0, :, 1], ys.reshape(-1)[-10:], atol=1e-4, rtol=0)
    torch.testing.assert_close(z[0], depth[1].reshape(-1)[-10:], atol=1e-5, rtol=0)
    torch.testing.assert_close(cloud.colors[-1], images[1, :, -1, -1])
    torch.testing.assert_close(cloud.weights[-1], 1 - 1 / conf[1, -1, -1])
    m = percentile_mask(conf, 40.0)
    assert abs(m[0].float().mean().item() - 0.6) < 0.02
    kept = lift_points(depth, conf, images, feats, cams, conf_percentile=40.0)
    assert len(kept) == int((m & torch.isfinite(depth) & (depth > 0)).sum())
    assert float(kept.weights.min()) >= float(confidence_to_weight(conf[m]).min())


def test_bad_inputs_raise():
    depth, conf, images, feats, cams = _scene(n=2)
    with pytest.raises(ValueError, match="conf"):
        lift_points(depth, conf[:1], images, feats, cams)
    with pytest.raises(ValueError, match="feats"):
        lift_points(depth, conf, images, feats[..., :-1], cams)
    with pytest.raises(ValueError, match="voxel_size"):
        VoxelAccumulator(0.0)


def test_ten_million_points():
    g = torch.Generator().manual_seed(1)
    P = 10_000_000
    p = torch.rand(P, 3, generator=g) * 2.0 - 1.0
    w = torch.rand(P, generator=g) * 0.9 + 0.1
    cloud = PointCloud(p, torch.zeros(P, 3), torch.zeros(P, 0), w)
    v = voxelize(cloud, 0.02)  # 100^3 = 1e6 voxels, ~10 points each
    grid = torch.floor(p.double() / 0.02).long()
    flat = ((grid[:, 0] + 50) * 100 + grid[:, 1] + 50) * 100 + grid[:, 2] + 50
    # Poisson: a few voxels stay empty
    assert len(v) == int(torch.bincount(flat, minlength=100**3).gt(0).sum()) > 999_000
    assert int(v.counts.sum()) == P
    lo = v.coords.double() * 0.02
    assert bool(((v.centers.double() >= lo - 1e-6) & (v.centers.double() <= lo + 0.02 + 1e-6)).all())
    # spot check one voxel against a direct computation
    c0 = v.coords[12345]
    sel = (grid == c0).all(1)
    want = (w[sel, None].double() * p[sel].double()).sum(0) / w[sel].double().sum()
    torch.testing.assert_close(v.centers[12345].double(), want, atol=1e-6, rtol=0)
    assert float(v.conf[12345]) == float(w[sel].min())


def test_paper_weighting_weights_the_means_with_kappa():
    """head.voxel.weighting="paper": x_v, a_v, f_v are kappa-weighted means (paper § Network
    Architecture), k_v = min(1 - 1/kappa) as under the default, checked against numpy by hand."""
    import numpy as np

    from voxeltto.core.cameras import Cameras
    from voxeltto.head.lift import lift_points
    from voxeltto.head.voxelize import voxelize

    g = torch.Generator().manual_seed(3)
    H, W = 4, 6
    depth = torch.full((1, H, W), 2.0)
    conf = 1 + 20 * torch.rand(1, H, W, generator=g)
    images = torch.rand(1, 3, H, W, generator=g)
    feats = torch.randn(1, 5, H, W, generator=g)
    K = torch.tensor([[[3.0, 0, 3.0], [0, 3.0, 2.0], [0, 0, 1]]])
    w2c = torch.eye(4)
    w2c[:3, 3] = -5.0  # world = camera + 5: every point in the voxel [0, 10)^3
    cams = Cameras(w2c[None], K, H, W)
    out = {}
    for mode in ("sigmoid", "paper"):
        out[mode] = voxelize(lift_points(depth, conf, images, feats, cams, weighting=mode), 10.0)  # one voxel
    assert len(out["paper"]) == 1
    k = conf.reshape(-1).double().numpy()
    f = feats[0].permute(1, 2, 0).reshape(-1, 5).double().numpy()
    a = images[0].permute(1, 2, 0).reshape(-1, 3).double().numpy()
    for mode, w in (("sigmoid", 1 - 1 / k), ("paper", k)):
        v = out[mode]
        np.testing.assert_allclose(v.feats[0].double().numpy(), (w[:, None] * f).sum(0) / w.sum(), rtol=1e-5)
        np.testing.assert_allclose(v.colors[0].double().numpy(), (w[:, None] * a).sum(0) / w.sum(), rtol=1e-5)
        np.testing.assert_allclose(float(v.conf[0]), (1 - 1 / k).min(), rtol=1e-6)
    assert not torch.allclose(out["paper"].feats, out["sigmoid"].feats, rtol=1e-3)
    with pytest.raises(ValueError, match="weighting"):
        lift_points(depth, conf, images, feats, cams, weighting="mean")
