"""Unit checks of the VFM pieces: reference views, pose encoding vs core.Cameras, RoPE, prefix
caching and chunked DPT against the plain forward."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.core.cameras import Cameras, intrinsics_matrix
from voxeltto.core.geometry import make_w2c, quat_to_rotmat
from voxeltto.vfm import DA3Config, DA3Net
from voxeltto.vfm.pose_encoding import decode_pose_encoding, encoder_pose_encoding
from voxeltto.vfm.ref_view import reorder, restore_order, select_reference_view
from voxeltto.vfm.rope import apply_rope, local_positions, rope_tables


def tiny_cfg(**kw) -> DA3Config:
    base = dict(name="vits", embed_dim=64, depth=6, num_heads=2, alt_start=2, qknorm_start=2, rope_start=2,
                out_layers=[2, 3, 4, 5], head_features=16, head_out_channels=[8, 16, 32, 32], cam_enc_heads=2)
    base.update(kw)
    return DA3Config(**base)


def random_net(seed=0, **kw) -> DA3Net:
    torch.manual_seed(seed)
    net = DA3Net(tiny_cfg(**kw)).eval()
    with torch.no_grad():  # LayerScale 1 / zero biases are too tame to catch ordering bugs
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return net


def random_cams(n, H, W, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    w2c = make_w2c(quat_to_rotmat(q), torch.randn(n, 3, generator=g))
    f = 50 + 10 * torch.rand(n, generator=g)
    K = intrinsics_matrix(f, f * 1.1, torch.full((n,), W / 2), torch.full((n,), H / 2))
    return Cameras(w2c, K, H, W)


@pytest.mark.parametrize("S,ref", [(4, 0), (4, 2), (5, 4), (3, 1)])
def test_reorder_restore_roundtrip(S, ref):
    x = torch.arange(2 * S).reshape(2, S).float()[..., None]
    r = torch.tensor([ref, 0])
    y = reorder(x, r)
    assert y[0, 0, 0] == ref and y[1].squeeze().tolist() == list(range(S, 2 * S))
    others = [i for i in range(S) if i != ref]
    assert y[0, 1:, 0].tolist() == others
    assert torch.equal(restore_order(y, r), x)


def test_select_reference_strategies():
    x = torch.randn(2, 5, 3, 8)
    assert select_reference_view(x, "first").tolist() == [0, 0]
    assert select_reference_view(x, "middle").tolist() == [2, 2]
    for s in ("saddle_balanced", "saddle_sim_range"):
        r = select_reference_view(x, s)
        assert r.shape == (2,) and ((0 <= r) & (r < 5)).all()
    # a view whose class token is the average direction is the most "balanced" in similarity
    with pytest.raises(ValueError, match="strategy"):
        select_reference_view(x, "best")


def test_pose_encoding_matches_core_cameras():
    H, W = 56, 84
    cams = random_cams(5, H, W)
    enc = encoder_pose_encoding(cams.w2c[None], cams.K[None], (H, W))[0]
    core = cams.to_da3_pose_encoding()
    # same quaternion up to sign (both w >= 0) and same fields
    torch.testing.assert_close(enc, core, rtol=1e-5, atol=1e-5)
    w2c, K = decode_pose_encoding(enc[None], (H, W))
    back = Cameras.from_da3_pose_encoding(enc, H, W)
    torch.testing.assert_close(w2c[0], back.w2c[:, :3], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(K[0], back.K, rtol=1e-5, atol=1e-4)
    # the decoder recovers the cameras (principal point at the centre here)
    torch.testing.assert_close(back.w2c, cams.w2c, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(back.K, cams.K, rtol=1e-5, atol=1e-3)


def test_rope_is_relative():
    # <R(p) q, R(p') k> depends only on p - p' (per axis): shift all positions, dots unchanged
    d = 16
    q, k = torch.randn(1, 1, 5, d), torch.randn(1, 1, 5, d)
    pos = local_positions(1, 4)
    c1, s1 = rope_tables(pos, d)
    c2, s2 = rope_tables(pos + torch.tensor([3, 7]), d)
    dots1 = apply_rope(q, c1, s1) @ apply_rope(k, c1, s1).transpose(-1, -2)
    dots2 = apply_rope(q, c2, s2) @ apply_rope(k, c2, s2).transpose(-1, -2)
    torch.testing.assert_close(dots1, dots2, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(apply_rope(q, c1, s1), q)
    # norms preserved (a rotation)
    torch.testing.assert_close(apply_rope(q, c2, s2).norm(dim=-1), q.norm(dim=-1))


@pytest.mark.parametrize("posed", [False, True])
def test_prefix_and_chunks_equal_plain_forward(posed):
    net = random_net()
    H, W = 28, 42
    x = torch.randn(1, 3, 3, H, W)
    ext = K = None
    if posed:
        cams = random_cams(3, H, W, seed=1)
        ext, K = cams.w2c[None], cams.K[None]
    with torch.no_grad():
        ref = net(x, ext, K, ref_view_strategy="saddle_balanced")
        for stop in (1, 2, 4):
            st = net.run_blocks(net.begin(x, ext, K, "saddle_balanced"), stop)
            out = net.finish(st)
            torch.testing.assert_close(out.depth, ref.depth, rtol=0, atol=0)
        net.cfg.dpt_chunk = 1
        ch = net(x, ext, K)
    torch.testing.assert_close(ch.depth, ref.depth, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ch.ray, ref.ray, rtol=1e-5, atol=1e-6)


def test_output_shapes_and_cameras():
    net = random_net()
    H, W = 28, 42
    with torch.no_grad():
        out = net(torch.randn(2, 2, 3, H, W))
    assert out.depth.shape == (2, 2, H, W) and out.depth_conf.shape == (2, 2, H, W)
    assert out.ray.shape == (2, 2, 16, 24, 6) and out.ray_conf.shape == (2, 2, 16, 24)
    assert out.patch_hw == (2, 3) and out.feats[0][0].shape == (2, 2, 6, 128)
    assert (out.depth > 0).all() and (out.depth_conf >= 1).all()
    cams = out.cameras(1)
    assert len(cams) == 2 and (cams.height, cams.width) == (H, W)
    torch.testing.assert_close(cams.cx, torch.full((2,), W / 2))
    # the encoding's fovs give the focal lengths
    fov_h = out.pose_enc[1, :, 7]
    torch.testing.assert_close(cams.fy, (H / 2) / torch.tan(fov_h / 2).clamp_min(1e-6))
    assert math.isfinite(float(out.extrinsics.sum()))


def test_bad_inputs():
    net = random_net()
    with pytest.raises(ValueError, match="multiple of 14"):
        net(torch.randn(1, 2, 3, 30, 42))
    with pytest.raises(ValueError, match="both"):
        net(torch.randn(1, 2, 3, 28, 42), extrinsics=torch.eye(4).expand(1, 2, 4, 4))
    with pytest.raises(ValueError, match="ref_view_strategy"):
        net(torch.randn(1, 3, 3, 28, 42), ref_view_strategy="nope")
    with pytest.raises(ValueError, match=r"\(B, N, 3, H, W\)"):
        net(torch.randn(2, 3, 28, 42))


def test_batch_items_are_independent():
    # B = 2 with per-item reference views (saddle) and cameras equals two B = 1 runs
    net = random_net()
    x = torch.randn(2, 3, 3, H := 28, W := 42, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        both = net(x, ref_view_strategy="saddle_balanced")
        for b in range(2):
            one = net(x[b:b + 1], ref_view_strategy="saddle_balanced")
            torch.testing.assert_close(both.depth[b:b + 1], one.depth, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(both.extrinsics[b:b + 1], one.extrinsics, rtol=1e-5, atol=1e-6)
        cams = [random_cams(3, H, W, seed=s) for s in (2, 3)]
        ext = torch.stack([c.w2c for c in cams])
        K = torch.stack([c.K for c in cams])
        posed = net(x, ext, K)
        one = net(x[1:], ext[1:], K[1:])
    torch.testing.assert_close(posed.depth[1:], one.depth, rtol=1e-5, atol=1e-6)
