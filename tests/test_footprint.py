"""Pixel footprints: voxel size and Gaussian scale in footprint units (issue 17; issue 18 item 6).

The footprint of a pixel is the world length it spans at its depth, z / sqrt(fx fy). With
``voxel.size_unit="footprint"`` and ``decoder.scale_unit="footprint"`` the head's output is
equivariant to the frame's scale: scaling depth and camera translations by c scales every mean
and scale by c and leaves the rest unchanged, which fixed frame units do not (the voxel count
changes with c).
"""

from __future__ import annotations

import pytest
import torch

from voxeltto.core.cameras import Cameras, intrinsics_matrix
from voxeltto.core.geometry import make_w2c, quat_to_rotmat
from voxeltto.head import DecoderConfig, HeadConfig, SelfSplittingDecoder
from voxeltto.head.head import VoxelHead
from voxeltto.head.lift import PointCloud, lift_points, pixel_footprint
from voxeltto.head.voxelize import VoxelAccumulator, voxelize
from voxeltto.model import VoxelTTOConfig


def _cams(n, h, w, scale=1.0):
    K = intrinsics_matrix(torch.tensor([40.0] * n), torch.tensor([60.0] * n),
                          torch.tensor([w / 2] * n), torch.tensor([h / 2] * n))
    w2c = []
    for i in range(n):
        q = torch.nn.functional.normalize(torch.tensor([1.0, 0.05 * i, -0.03 * i, 0.02]), dim=0)
        R = quat_to_rotmat(q)
        w2c.append(make_w2c(R, torch.tensor([0.3 * i, -0.1 * i, 0.2]) * scale))
    return Cameras(torch.stack(w2c), K, h, w)


def test_pixel_footprint_is_depth_over_geometric_mean_focal():
    K = intrinsics_matrix(torch.tensor([100.0]), torch.tensor([400.0]), torch.tensor([8.0]),
                          torch.tensor([8.0]))
    d = torch.full((1, 4, 5), 2.0)
    torch.testing.assert_close(pixel_footprint(d, K), torch.full((1, 4, 5), 2.0 / 200.0))
    cams = _cams(2, 6, 7)
    depth = 1.0 + torch.rand(2, 6, 7)
    depth[0, 0, 0] = 0.0  # dropped
    pc = lift_points(depth, torch.full_like(depth, 3.0), torch.rand(2, 3, 6, 7), torch.rand(2, 4, 6, 7), cams)
    keep = depth.reshape(-1) > 0
    torch.testing.assert_close(pc.footprints, (depth.reshape(-1) / (40.0 * 60.0) ** 0.5)[keep])


def test_voxel_footprint_is_the_weighted_mean_and_chunks_must_agree():
    t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    p = t([[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [0.7, 0.2, -0.3]])
    a, f = torch.zeros(3, 3, dtype=torch.float64), torch.zeros(3, 1, dtype=torch.float64)
    w = t([1.0, 3.0, 0.5])
    fp = t([0.1, 0.2, 0.05])
    v = voxelize(PointCloud(p, a, f, w, fp), 0.5)
    torch.testing.assert_close(v.footprint, t([(0.1 * 1 + 0.2 * 3) / 4, 0.05]))
    # streamed in two chunks (the long-sequence path): the same
    acc = VoxelAccumulator(0.5)
    acc.add(PointCloud(p[:1], a[:1], f[:1], w[:1], fp[:1]))
    acc.add_points(p[1:], a[1:], f[1:], w[1:], footprints=fp[1:])
    torch.testing.assert_close(acc.result().footprint, v.footprint)
    assert voxelize(PointCloud(p, a, f, w), 0.5).footprint is None
    mixed = VoxelAccumulator(0.5)
    mixed.add(PointCloud(p[:1], a[:1], f[:1], w[:1], fp[:1]))
    with pytest.raises(ValueError, match="footprints"):
        mixed.add(PointCloud(p[1:], a[1:], f[1:], w[1:]))


def test_decoder_footprint_unit_prior_and_missing_footprint():
    torch.manual_seed(0)
    cfg = DecoderConfig(gaussians_per_voxel=2, hidden=8, scale_unit="footprint", scale_prior_voxels=0.5)
    dec = SelfSplittingDecoder(6, cfg)
    V = 5
    fp = torch.tensor([0.01, 0.02, 0.05, 0.1, 1.0])
    with torch.no_grad():
        g = dec(torch.randn(V, 6), torch.randn(V, 3), torch.rand(V, 3), 0.02, fp).gaussians
    # the untrained Gaussian is half a footprint wide, whatever the voxel size
    torch.testing.assert_close(g.scales, (0.5 * fp).repeat_interleave(2)[:, None].expand(-1, 3))
    with pytest.raises(ValueError, match="footprint"):
        dec(torch.randn(V, 6), torch.randn(V, 3), torch.rand(V, 3), 0.02)
    with pytest.raises(Exception, match="scale_unit"):
        DecoderConfig(scale_unit="metres")


def _head_out(cfg, scale):
    torch.manual_seed(0)
    head = VoxelHead(cfg).eval()
    n, h, w = 2, 28, 28
    g = torch.Generator().manual_seed(1)
    feats = [torch.randn(n, 4, 64, generator=g) for _ in range(4)]
    images = torch.rand(n, 3, h, w, generator=g)
    depth = (1.0 + torch.rand(n, h, w, generator=g)) * scale
    conf = 1.5 + torch.rand(n, h, w, generator=g)
    with torch.no_grad():
        return head(feats, images, depth, conf, _cams(n, h, w, scale))


def test_footprint_units_make_the_head_equivariant_to_the_frame_scale():
    cfg = HeadConfig.preset("tiny")
    cfg.voxel.size_unit, cfg.voxel.voxel_size = "footprint", 1.0
    cfg.decoder.scale_unit, cfg.decoder.scale_prior_voxels = "footprint", 0.5
    c = 4.0  # a power of two: the scaled frame is exact in float32
    a, b = _head_out(cfg, 1.0), _head_out(cfg, c)
    assert len(a.voxels) == len(b.voxels) > 10
    assert b.voxels.voxel_size == pytest.approx(c * a.voxels.voxel_size, rel=1e-6)
    ga, gb = a.decoded.gaussians, b.decoded.gaussians
    torch.testing.assert_close(gb.means, c * ga.means, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(gb.scales, c * ga.scales, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(gb.opacities, ga.opacities)
    torch.testing.assert_close(gb.sh, ga.sh, rtol=1e-5, atol=1e-6)
    # the median footprint sets the voxel: one voxel per footprint (the same draws as _head_out)
    g = torch.Generator().manual_seed(1)
    [torch.randn(2, 4, 64, generator=g) for _ in range(4)], torch.rand(2, 3, 28, 28, generator=g)
    depth = 1.0 + torch.rand(2, 28, 28, generator=g)
    assert a.voxels.voxel_size == pytest.approx(float(depth.median()) / (40.0 * 60.0) ** 0.5, rel=1e-6)
    # fixed frame units are not equivariant: the grid is c^2 times denser in the small frame
    fixed = HeadConfig.preset("tiny")
    fixed.voxel.voxel_size = 0.02
    assert len(_head_out(fixed, 1.0).voxels) != len(_head_out(fixed, c).voxels)


def test_presets_units():
    tiny = VoxelTTOConfig.preset("tiny").head
    assert (tiny.voxel.size_unit, tiny.voxel.voxel_size) == ("footprint", 1.0)
    assert (tiny.decoder.scale_unit, tiny.decoder.scale_prior_voxels) == ("footprint", 0.5)
    giant = VoxelTTOConfig.preset("da3-giant").head  # the paper's: 0.002 in the normalised frame
    got = (giant.voxel.size_unit, giant.voxel.voxel_size, giant.decoder.scale_unit)
    assert got == ("frame", 0.002, "voxel")


def test_metric_voxel_size_is_a_length_in_the_given_cameras_units():
    """size_unit="metric": 0.002 in the given cameras' units (metres), i.e. voxel_size * s in the
    head frame (s: user -> head scale); the same scene given in other units gets another grid,
    while "frame" is blind to the units. Without given cameras: the frame's length."""
    from voxeltto.build import build_model
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views

    head = VoxelHead(HeadConfig.preset("tiny"))
    head.cfg.voxel.size_unit, head.cfg.voxel.voxel_size = "metric", 0.002
    d, cams = torch.ones(1, 4, 4), _cams(1, 4, 4)
    assert head.resolve_voxel_size(d, cams, user_scale=0.25) == pytest.approx(0.0005)
    assert head.resolve_voxel_size(d, cams) == pytest.approx(0.002)  # no units: the frame's length
    with pytest.raises(ValueError, match="user_scale"):
        head.resolve_voxel_size(d, cams, user_scale=0.0)
    scene = make_scene(31, "room")
    views = render_views(scene, make_trajectory(scene, 3, "video", 28, 28, seed=31))
    counts = {}
    for unit in ("frame", "metric"):
        model, _ = build_model("tiny", "random", overrides=[f"head.voxel.size_unit={unit}",
                                                              "head.voxel.voxel_size=0.3"], seed=0)
        model.eval()
        for c in (1.0, 4.0):  # the same room in metres and in quarter-metres
            cams = Cameras(views.cameras.w2c.clone(), views.cameras.K, 28, 28)
            cams.w2c[:, :3, 3] *= c
            with torch.no_grad():
                out = model(views.images, cams)
            counts[unit, c] = len(out.voxels)
    assert counts["frame", 1.0] == counts["frame", 4.0]  # normalised: the units do not matter
    assert counts["metric", 1.0] < 1500  # voxels of 0.3 m merge pixels
    assert counts["metric", 4.0] > 1.5 * counts["metric", 1.0]  # a finer grid in the smaller units
