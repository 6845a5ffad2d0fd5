"""Head pieces: decoder prior and bounds, U-Net alignment and backend agreement, feature DPT shapes,
scene normalisation round trips."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.core.cameras import Cameras, intrinsics_matrix
from voxeltto.core.config import ConfigError
from voxeltto.core.geometry import make_w2c, quat_to_rotmat
from voxeltto.core.sh import sh_to_rgb
from voxeltto.head import (
    DecoderConfig,
    FeatureDPT,
    FeatureDPTConfig,
    HeadConfig,
    SelfSplittingDecoder,
    SparseUNet,
    UNetConfig,
    gaussians_to_user,
    normalize_cameras,
    transform_gaussians,
)
from voxeltto.head.decoder import split_prior_offsets
from voxeltto.head.sparse import SparseTensor, spconv_backend


@pytest.mark.parametrize("n", [1, 2, 4])
def test_decoder_prior_is_exact(n):
    torch.manual_seed(0)
    cfg = DecoderConfig(gaussians_per_voxel=n, hidden=16)
    dec = SelfSplittingDecoder(12, cfg)
    V, s = 7, 0.01
    centers, colors = torch.randn(V, 3), torch.rand(V, 3)
    with torch.no_grad():  # values only (float() of a grad-requiring tensor warns)
        out = dec(torch.randn(V, 12), centers, colors, s)
    g = out.gaussians
    assert len(g) == V * n
    assert out.voxel.tolist() == [v for v in range(V) for _ in range(n)]
    assert out.child.tolist() == list(range(n)) * V
    want_means = centers[:, None] + s * cfg.split_spread_voxels * split_prior_offsets(n)[None]
    torch.testing.assert_close(g.means, want_means.reshape(-1, 3), atol=1e-6, rtol=0)
    if n > 1:  # children start apart (distinct) and centred on x_v
        torch.testing.assert_close(g.means.view(V, n, 3).mean(1), centers, atol=1e-6, rtol=0)
        assert float((g.means.view(V, n, 3)[:, 0] - g.means.view(V, n, 3)[:, 1]).norm(dim=-1).min()) > 0
    torch.testing.assert_close(g.scales, torch.full((V * n, 3), s * cfg.scale_prior_voxels))
    torch.testing.assert_close(g.opacities, torch.full((V * n,), cfg.opacity_prior))
    torch.testing.assert_close(g.quats, torch.tensor([[1.0, 0, 0, 0]]).expand(V * n, 4))
    assert g.sh.shape == (V * n, 9, 3)
    torch.testing.assert_close(sh_to_rgb(g.sh[:, 0]), colors.repeat_interleave(n, 0), atol=1e-6, rtol=0)
    assert float(g.sh[:, 1:].abs().max()) == 0.0
    g.validate()


def test_decoder_bounds_under_large_outputs():
    torch.manual_seed(1)
    cfg = DecoderConfig(gaussians_per_voxel=2, hidden=8)
    dec = SelfSplittingDecoder(4, cfg)
    with torch.no_grad():
        for m in (dec.geometry[-1], dec.appearance[-1]):
            m.weight.normal_(std=100.0)
    V, s = 50, 0.002
    centers = torch.randn(V, 3)
    g = dec(torch.randn(V, 4), centers, torch.rand(V, 3), s).gaussians
    off = (g.means.view(V, 2, 3) - centers[:, None]).abs()
    assert float(off.max()) <= cfg.offset_voxels * s * (1 + 1e-5)
    assert float(g.scales.min()) >= cfg.scale_min_voxels * s * (1 - 1e-5)
    assert float(g.scales.max()) <= cfg.scale_max_voxels * s * (1 + 1e-5)
    torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(2 * V))
    assert bool(((g.opacities >= 0) & (g.opacities <= 1)).all())
    # gradients reach both branches' first layers once the last layers are non-zero
    loss = g.means.sum() + g.sh.sum() + g.scales.sum()
    loss.backward()
    assert float(dec.geometry[0].weight.grad.abs().sum()) > 0
    assert float(dec.appearance[0].weight.grad.abs().sum()) > 0


def test_decoder_config_validation():
    with pytest.raises(ConfigError, match="1, 2 or 4"):
        DecoderConfig(gaussians_per_voxel=3)
    with pytest.raises(ConfigError, match="scale"):
        DecoderConfig(scale_prior_voxels=10.0)


def _voxels(seed=0, n=300):
    g = torch.Generator().manual_seed(seed)
    c = torch.unique(torch.randint(-6, 6, (n, 3), generator=g), dim=0)
    return c


def test_unet_keeps_voxel_order_and_is_translation_equivariant():
    torch.manual_seed(2)
    c = _voxels()
    net = SparseUNet(5, UNetConfig(channels=[8, 16, 16], blocks=1))
    with torch.no_grad():  # the residual blocks start as identities: perturb them
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    f = torch.randn(len(c), 5)
    y = net(SparseTensor.from_coords(f, c, backend="torch"))
    assert torch.equal(y.coords[:, 1:], c) and y.feats.shape == (len(c), 8)
    # shifting by a multiple of 2^(levels-1) keeps every parent grouping: same output
    y2 = net(SparseTensor.from_coords(f, c + torch.tensor([4, -8, 12]), backend="torch"))
    torch.testing.assert_close(y.feats, y2.feats, atol=1e-5, rtol=1e-5)
    # a random permutation of the input rows permutes the output rows the same way
    perm = torch.randperm(len(c))
    y3 = net(SparseTensor.from_coords(f[perm], c[perm], backend="torch"))
    torch.testing.assert_close(y3.feats, y.feats[perm], atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not spconv_backend.available(), reason="spconv not installed")
def test_unet_backends_agree_with_one_state_dict():
    torch.manual_seed(3)
    c = _voxels(seed=3, n=250)
    net = SparseUNet(5, UNetConfig(channels=[8, 16], blocks=1))
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    other = SparseUNet(5, UNetConfig(channels=[8, 16], blocks=1, backend="spconv"))
    other.load_state_dict(net.state_dict())  # the same checkpoint serves both
    f = torch.randn(len(c), 5)
    a = net(SparseTensor.from_coords(f, c, backend="torch")).feats
    b = other(SparseTensor.from_coords(f, c, backend="spconv")).feats
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_feature_dpt_shapes_and_checks():
    torch.manual_seed(4)
    cfg = FeatureDPTConfig(dim_in=32, features=8, out_channels=[4, 8, 16, 16], feature_dim=6,
                           image_channels=4, chunk=1)
    dpt = FeatureDPT(cfg)
    n, H, W = 2, 28, 42
    feats = [torch.randn(n, 2 * 3, 32) for _ in range(4)]
    images = torch.rand(n, 3, H, W)
    out = dpt(feats, images)
    assert out.shape == (n, 6, H, W)
    # chunking views changes nothing
    dpt.cfg.chunk = 8
    torch.testing.assert_close(dpt(feats, images), out, atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="patch features"):
        dpt([f[:, :-1] for f in feats], images)
    with pytest.raises(ValueError, match="multiple"):
        dpt(feats, torch.rand(n, 3, 27, 42))


def test_feature_dpt_rgb_path_is_full_resolution_and_local():
    """One changed pixel changes the features at that pixel and only in its 5 x 5 window (two 3x3
    convs, then a 1x1 fuse): the RGB branch is per pixel at full resolution, and the heavy convs
    (on the token features) never see the image."""
    torch.manual_seed(5)
    cfg = FeatureDPTConfig(dim_in=32, features=8, out_channels=[4, 8, 16, 16], feature_dim=6,
                           image_channels=4)
    dpt = FeatureDPT(cfg).double()
    feats = [torch.randn(1, 2 * 3, 32, dtype=torch.float64) for _ in range(4)]
    images = torch.rand(1, 3, 28, 42, dtype=torch.float64)
    bumped = images.clone()
    bumped[0, :, 10, 20] += 0.5
    diff = (dpt(feats, bumped) - dpt(feats, images)).abs().amax(1)[0]  # (H, W)
    assert diff[10, 20] > 1e-6
    window = torch.zeros_like(diff, dtype=torch.bool)
    window[8:13, 18:23] = True
    assert float(diff[~window].max()) == 0.0


def _cams(n=3):
    Rs = torch.stack([quat_to_rotmat(torch.tensor([math.cos(a), 0.2 * math.sin(a), math.sin(a), 0.1]))
                      for a in (0.1 * torch.arange(n)).tolist()])
    ts = torch.tensor([[0.5, 1.0, -2.0], [1.5, 0.0, -1.0], [3.0, 0.5, 0.0]])[:n]
    K = intrinsics_matrix(torch.full((n,), 30.0), torch.full((n,), 30.0), torch.full((n,), 20.0),
                          torch.full((n,), 14.0))
    return Cameras(make_w2c(Rs, ts), K, 28, 40)


def test_normalisation_frames_and_user_roundtrip():
    cams = _cams()
    ncams, sim = normalize_cameras(cams)
    torch.testing.assert_close(ncams.w2c[0], torch.eye(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(ncams.centers.norm(dim=-1).mean(), torch.tensor(1.0), atol=1e-5, rtol=0)
    # projections are unchanged by the similarity
    pts = torch.randn(10, 3) + torch.tensor([0, 0, 4.0])
    uv, _ = cams.project(pts)
    uv_n, _ = ncams.project(sim.apply_points(pts))
    torch.testing.assert_close(uv, uv_n, atol=1e-3, rtol=1e-4)
    # single view: the median depth becomes 1
    d = torch.full((1, 28, 40), 4.0)
    _, sim1 = normalize_cameras(cams[0], d)
    torch.testing.assert_close(sim1.s, torch.tensor(0.25))
    # Gaussians: head frame -> user frame is the inverse similarity (means, scales, rotations)
    from voxeltto.core.gaussians import Gaussians

    g = Gaussians(torch.randn(5, 3), torch.randn(5, 4), torch.rand(5, 3), torch.rand(5), torch.randn(5, 9, 3))
    back = gaussians_to_user(transform_gaussians(g, sim), sim)
    torch.testing.assert_close(back.means, g.means, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(back.scales, g.scales, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(back.covariances(), g.covariances(), atol=1e-5, rtol=1e-4)


def test_head_presets_build_and_roundtrip(tmp_path):
    for name in HeadConfig.presets():
        cfg = HeadConfig.preset(name)
        cfg.save(tmp_path / f"{name}.yaml")
        assert HeadConfig.load(tmp_path / f"{name}.yaml") == cfg
        assert cfg.voxel.voxel_size == 0.002
