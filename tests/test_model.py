"""The assembled VoxelTTO: parameter counts per preset, frozen VFM, frames, and the untrained
prior rendering its own input views through the V renderer."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.core.cameras import Cameras, intrinsics_matrix
from voxeltto.core.geometry import make_w2c, quat_to_rotmat
from voxeltto.head import HeadConfig, VoxelHead
from voxeltto.metrics import psnr
from voxeltto.model import VoxelTTO, VoxelTTOConfig
from voxeltto.render import render

PAPER_HEAD_GIANT = 75.3e6


def _count(model, trainable=None):
    return sum(p.numel() for p in model.parameters() if trainable is None or p.requires_grad == trainable)


def test_parameter_counts_per_preset():
    rows = []
    for name in ("tiny", "da3-small", "da3-base", "da3-large", "da3-giant"):
        with torch.device("meta"):
            m = VoxelTTO.from_preset(name)
        tr, total = _count(m, True), _count(m)
        assert tr == _count(m.head) > 0  # only the head trains
        assert _count(m.vfm, True) == 0
        rows.append((name, tr, total))
        print(f"{name:10s} trainable head {tr / 1e6:8.3f} M   whole model {total / 1e9:6.3f} B")
    counts = {n: (t, a) for n, t, a in rows}
    head_giant, total_giant = counts["da3-giant"]
    assert abs(head_giant - PAPER_HEAD_GIANT) / PAPER_HEAD_GIANT < 0.05
    assert abs(total_giant - 1.39e9) / 1.39e9 < 0.02
    assert counts["tiny"][0] < counts["da3-small"][0] < counts["da3-base"][0] < head_giant


def _images(n=2, H=28, W=42):
    ys, xs = torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij")
    img = torch.stack([0.5 + 0.4 * torch.sin(6 * xs), 0.5 + 0.4 * torch.cos(5 * ys), 0.3 + 0.4 * xs * ys])
    return torch.stack([img.roll(3 * i, -1) for i in range(n)])


def _cams(n=2, H=28, W=42, f=40.0):
    R = torch.stack([quat_to_rotmat(torch.tensor([math.cos(0.05 * i), 0.0, math.sin(0.05 * i), 0.0]))
                     for i in range(n)])
    t = torch.tensor([[0.2, 0.1, 3.0], [-0.7, 0.1, 3.2], [0.4, -0.3, 2.9]])[:n]
    K = intrinsics_matrix(torch.full((n,), f), torch.full((n,), f), torch.full((n,), W / 2),
                          torch.full((n,), H / 2))
    return Cameras(make_w2c(R, t), K, H, W)


def _psnr(a, b):
    return psnr(a, b, clip=False)


def test_forward_freezes_vfm_and_trains_head():
    torch.manual_seed(0)
    m = VoxelTTO.from_preset("tiny").train()
    assert not m.vfm.training and m.head.training
    ims = _images()
    out = m(ims)
    g = out.gaussians
    n = m.cfg.head.decoder.gaussians_per_voxel
    assert len(g) == n * len(out.voxels) and out.voxel.max() == len(out.voxels) - 1
    assert out.pixel_feats.shape == (2, m.cfg.head.dpt.feature_dim, 28, 42)
    (g.means.sum() + g.sh.sum() + g.opacities.sum() + g.scales.sum()).backward()
    assert all(p.grad is None for p in m.vfm.parameters())
    assert sum(float(p.grad.abs().sum()) for p in m.head.parameters() if p.grad is not None) > 0
    assert m.head.feature_dpt.projects[0].weight.grad is not None  # reached through the voxel means
    # deterministic
    m.eval()
    with torch.no_grad():
        a, b = m(ims), m(ims)
    assert torch.equal(a.gaussians.means, b.gaussians.means) and torch.equal(a.gaussians.sh, b.gaussians.sh)


def test_given_cameras_define_the_frame_and_user_units():
    torch.manual_seed(1)
    m = VoxelTTO.from_preset("tiny").eval()
    cams = _cams()
    with torch.no_grad():
        out = m(_images(), cams)
    torch.testing.assert_close(out.cameras.w2c[0], torch.eye(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.cameras.centers.norm(dim=-1).mean(), torch.tensor(1.0), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.cameras_user().w2c, cams.w2c, atol=1e-5, rtol=0)
    gu = out.gaussians_user()
    s = float(out.normalization.s)
    torch.testing.assert_close(out.normalization.apply_points(gu.means), out.gaussians.means,
                               atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(gu.scales * s, out.gaussians.scales, atol=1e-7, rtol=1e-5)
    with pytest.raises(ValueError, match="do not match"):
        m(_images(), cams[0])


def test_untrained_tiny_model_renders_its_input_views():
    """The prior: Gaussians at x_v with DC colour a_v reproduce the inputs (V renderer)."""
    torch.manual_seed(2)
    m = VoxelTTO.from_preset("tiny").eval()
    ims, cams = _images(), _cams()
    with torch.no_grad():
        _, _, depth, _ = m.run_vfm(ims, cams)
        # a random VFM predicts an arbitrary depth scale: match the voxel to its pixel footprint
        m.head.cfg.voxel.voxel_size = float(depth.median() / cams.fx[0])
        out = m(ims, cams)
        r = render(out.gaussians_user(), cams, mode="V")
    psnr = _psnr(r.rgb, ims)
    flat = _psnr(ims.mean((2, 3), keepdim=True).expand_as(ims), ims)
    print("untrained tiny model PSNR", psnr.tolist(), "flat", flat.tolist())
    assert bool((psnr > flat + 8.0).all())


def test_prior_fuses_overlapping_views_of_a_plane():
    """Three views of a textured plane through the head (stand-in VFM outputs): voxels merge the
    views' pixels (fewer Gaussians than pixels) and the prior renders every view."""
    torch.manual_seed(3)
    n, H, W, f = 3, 28, 42, 40.0
    ang = [0.0, 0.15, -0.15]
    R = torch.stack([quat_to_rotmat(torch.tensor([math.cos(a / 2), 0.0, math.sin(a / 2), 0.0])) for a in ang])
    C = torch.tensor([[0.0, 0, 0], [0.3, 0, 0], [-0.3, 0.05, 0]])
    K = intrinsics_matrix(torch.full((n,), f), torch.full((n,), f), torch.full((n,), W / 2),
                          torch.full((n,), H / 2))
    cams = Cameras(make_w2c(R, -(R @ C[:, :, None])[..., 0]), K, H, W)
    o, d = cams.rays(normalize=False)
    pts = o + ((2.0 - o[..., 2]) / d[..., 2])[..., None] * d  # plane z = 2
    depth = cams.world_to_camera(pts.reshape(n, -1, 3))[..., 2].reshape(n, H, W)
    x, y = pts[..., 0], pts[..., 1]
    img = torch.stack([0.5 + 0.4 * torch.sin(4 * x), 0.5 + 0.4 * torch.cos(5 * y),
                       0.5 + 0.3 * torch.sin(3 * (x + y))], 1)
    head = VoxelHead(HeadConfig.preset("tiny")).eval()
    feats = [torch.randn(n, (H // 14) * (W // 14), 64) for _ in range(4)]
    with torch.no_grad():
        out = head(feats, img, depth, torch.full((n, H, W), 5.0), cams, voxel_size=2.0 / f)
        r = render(out.decoded.gaussians, cams, mode="V")
    assert len(out.voxels) < 0.75 * n * H * W  # overlapping views share voxels
    # voxel centres lie on the plane (weighted means of on-plane points)
    z = out.voxels.centers[:, 2]
    torch.testing.assert_close(z, torch.full_like(z, 2.0), atol=1e-5, rtol=0)
    psnr = _psnr(r.rgb, img)
    flat = _psnr(img.mean((2, 3), keepdim=True).expand_as(img), img)
    print("plane prior PSNR", psnr.tolist(), "flat", flat.tolist())
    assert bool((psnr > flat + 8.0).all())


def test_config_checks():
    cfg = VoxelTTOConfig.preset("tiny")
    cfg.head.dpt.dim_in = 10
    with pytest.raises(ValueError, match="dim_in"):
        VoxelTTO(cfg)


def test_load_vfm_weights_skips_da3_gs_head(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(5)
    src = VoxelTTO.from_preset("tiny")
    sd = {k: v + 0.01 * torch.randn_like(v) if v.is_floating_point() else v
          for k, v in src.vfm.state_dict().items()}
    save_file({**sd, "gs_head.extra.weight": torch.zeros(2)}, str(tmp_path / "model.safetensors"))
    dst = VoxelTTO.from_preset("tiny")
    dst.load_vfm(tmp_path / "model.safetensors")
    for k, v in dst.vfm.state_dict().items():
        assert torch.equal(v, sd[k]), k
    assert all(not p.requires_grad for p in dst.vfm.parameters())
    del sd[next(iter(sd))]
    save_file(sd, str(tmp_path / "bad.safetensors"))
    with pytest.raises(FileNotFoundError, match="does not match"):
        dst.load_vfm(tmp_path / "bad.safetensors")
