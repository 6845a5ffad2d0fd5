"""Photometric depth refinement with the given cameras (tto.refine): the true depth of a
ray-cast room is recovered from a distorted copy, kept when it is already right, and the
sweep respects its band, invalid pixels, textureless images and similarity transforms; the
free-space filter drops floaters and keeps true and merely occluded points."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.core.cameras import Cameras
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.tto import TTOConfig, run_tto
from voxeltto.tto.refine import _median_filter, free_space_filter, refine_depth


@pytest.fixture(scope="module")
def room():
    """8 ray-cast views of a procedural room (exact depth), 42 x 56."""
    scene = make_scene(4321, "room")
    cams = make_trajectory(scene, 8, "video", 42, 56, seed=4321)
    return render_views(scene, cams)


def _absrel(d, gt):
    ok = torch.isfinite(gt) & (gt > 0)
    return float(((d - gt).abs() / gt)[ok].mean())


def _warp(room, amp=0.2):
    """The true depth times a smooth per-pixel factor exp(amp * field), field in [-1, 1], different
    per view: the kind of shape error a weak VFM makes after its scale has been fitted."""
    V, H, W = room.depths.shape
    y = torch.linspace(0, 1, H)[:, None]
    x = torch.linspace(0, 1, W)[None]
    fields = torch.stack([torch.sin(2.1 * x * (v + 1) + 3.0 * y + v) * torch.cos(1.7 * y - v)
                          for v in range(V)])
    return room.depths * torch.exp(amp * fields)


def test_recovers_the_true_depth_from_a_smooth_distortion(room):
    warped = _warp(room)
    before = _absrel(warped, room.depths)
    out, info = refine_depth(warped, room.cameras, room.images)
    after = _absrel(out, room.depths)
    assert before > 0.07, before  # the distortion is substantial
    assert after < 0.3 * before, (before, after)
    assert info["changed"] > 0.5 and info["mean_abs_log"] > 0.02, info
    # the median of the factors is what removes the per-pixel arg-min's isolated wrong picks
    raw, _ = refine_depth(warped, room.cameras, room.images, smooth=1)
    assert after < 0.75 * _absrel(raw, room.depths)


def test_median_filter_matches_a_direct_window_median():
    g = torch.Generator().manual_seed(3)
    x = torch.rand(6, 7, generator=g)
    x[2, 3] = x[0, 0] = float("nan")
    got = _median_filter(x, 3)
    p = torch.nn.functional.pad(x[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    for r in range(6):
        for c in range(7):
            w = p[r:r + 3, c:c + 3].reshape(-1)
            w = w[torch.isfinite(w)]
            assert float(got[r, c]) == float(w.sort().values[(len(w) - 1) // 2])  # lower median, as torch
    assert torch.isnan(_median_filter(torch.full((3, 3), float("nan")), 3)).all()


def test_keeps_a_depth_that_is_already_right(room):
    out, _ = refine_depth(room.depths, room.cameras, room.images)
    assert _absrel(out, room.depths) < 0.012


def test_stays_in_its_band_and_keeps_invalid_pixels(room):
    d = _warp(room, amp=0.6)  # far outside the band in places
    d[0, :5, :7] = float("nan")
    d[1, 10, 10] = 0.0
    span = 1.2
    out, _ = refine_depth(d, room.cameras, room.images, span=span, steps=11)
    ok = torch.isfinite(d) & (d > 0)
    ratio = out[ok] / d[ok]
    assert float(ratio.max()) <= span * (1 + 1e-5) and float(ratio.min()) >= (1 - 1e-5) / span
    assert torch.isnan(out[0, :5, :7]).all() and out[1, 10, 10] == 0
    assert out.shape == d.shape and out.dtype == d.dtype


def test_textureless_images_keep_the_input_depth(room):
    grey = torch.full_like(room.images, 0.5)
    warped = _warp(room)
    out, info = refine_depth(warped, room.cameras, grey)
    assert torch.equal(out, warped) and info["changed"] == 0.0


def test_similarity_invariance(room):
    """Scaling the world (camera centres and depth by c) scales the refined depth by c; a rigid
    motion of the world changes nothing."""
    warped = _warp(room)
    out, _ = refine_depth(warped, room.cameras, room.images)
    c = 3.7
    w2c = room.cameras.w2c.clone()
    w2c[:, :3, 3] *= c
    out_c, _ = refine_depth(warped * c, Cameras(w2c, room.cameras.K, room.height, room.width), room.images)
    assert torch.allclose(out_c, out * c, rtol=2e-3), float((out_c / (out * c) - 1).abs().max())
    a = 0.7
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1]])
    T[:3, 3] = torch.tensor([0.3, -1.1, 2.0])
    moved = Cameras(room.cameras.w2c @ torch.linalg.inv(T), room.cameras.K, room.height, room.width)
    out_m, _ = refine_depth(warped, moved, room.images)
    frac = float(((out_m - out).abs() > 1e-3 * out).float().mean())
    assert frac < 0.01, frac  # float32 round-off can flip a near-tie on a few pixels


def test_rejects_bad_input(room):
    d, cams, img = room.depths, room.cameras, room.images
    with pytest.raises(ValueError, match="odd"):
        refine_depth(d, cams, img, steps=10)
    with pytest.raises(ValueError, match="window"):
        refine_depth(d, cams, img, window=2)
    with pytest.raises(ValueError, match="span"):
        refine_depth(d, cams, img, span=1.0)
    with pytest.raises(ValueError, match="images"):
        refine_depth(d, cams, img[:, :, :-1])
    with pytest.raises(ValueError, match="cameras"):
        refine_depth(d, cams[:3], img)
    single, info = refine_depth(d[:1], cams[:1], img[:1])
    assert torch.equal(single, d[:1]) and "reason" in info


def test_chunking_does_not_change_the_result(room):
    warped = _warp(room)
    a, _ = refine_depth(warped, room.cameras, room.images)
    b, _ = refine_depth(warped, room.cameras, room.images, max_samples=room.height * room.width * 2)
    assert torch.equal(a, b)


def test_tto_lift_applies_the_refinement_when_configured(room):
    """Through the real TTO on a tiny random VFM: depth_refine=True moves the lift depth by the
    sweep of the scale-fitted depth and reports it; off, the lift depth is the scale-fitted one."""
    from voxeltto.model import VoxelTTOConfig
    from voxeltto.vfm import DA3Net

    torch.manual_seed(0)
    net = DA3Net(VoxelTTOConfig.preset("tiny").vfm)
    v = room.select(list(range(4)))
    cfg = TTOConfig(steps=2, lr=1e-2, progress=False)
    off = run_tto(net, v.images, v.cameras, cfg=cfg)
    on = run_tto(net, v.images, v.cameras, cfg=cfg.replace(depth_refine=True, refine_span=1.2))
    assert off.depth_refine is None and on.depth_refine is not None
    want, info = refine_depth(off.depth_lift, off.cameras_lift, v.images, span=1.2)
    assert torch.allclose(on.depth_lift, want) and info["changed"] == on.depth_refine["changed"]
    assert not torch.allclose(on.depth_lift, off.depth_lift)


def test_backend_override_switches_the_refinement(room):
    """VoxelTTOBackend.optimize(depth_refine=...) overrides the preset (tiny: on) and reports it."""
    from voxeltto.model import VoxelTTO, VoxelTTOConfig
    from voxeltto.pipeline import VoxelTTOBackend

    torch.manual_seed(0)
    assert VoxelTTOConfig.preset("tiny").tto.depth_refine
    be = VoxelTTOBackend(VoxelTTO(VoxelTTOConfig.preset("tiny")))
    v = room.select(list(range(3)))
    on, _ = be.optimize(v.images, v.cameras, 1, progress=False)
    off, _ = be.optimize(v.images, v.cameras, 1, progress=False, depth_refine=False)
    assert on.depth_refine is not None and on.depth_refine["changed"] > 0 and off.depth_refine is None
    assert not torch.allclose(on.depth, off.depth)


def test_free_space_filter_keeps_the_true_depth(room):
    keep, info = free_space_filter(room.depths, room.cameras)
    assert info["dropped"] < 0.01 and keep.float().mean() > 0.99, info


def test_free_space_filter_drops_floaters_and_keeps_occluded_points(room):
    d = room.depths.clone()
    d[2, 10:20, 20:35] *= 0.5  # pulled towards camera 2: in front of what the others see
    d[5, 10:20, 20:35] *= 1.6  # pushed away from camera 5: behind surfaces, only occluded
    d[0, :3, :3] = float("nan")
    keep, info = free_space_filter(d, room.cameras)
    assert float(keep[2, 10:20, 20:35].float().mean()) < 0.1
    assert float(keep[5, 10:20, 20:35].float().mean()) > 0.9
    assert not keep[0, :3, :3].any()
    rest = torch.ones_like(keep)
    rest[2, 10:20, 20:35] = rest[5, 10:20, 20:35] = False
    rest[0, :3, :3] = False
    # true points survive, except some where view 5's too-far depth makes them look like floaters
    # to view 5 (the price of min_views=1; other views' points cover those surfaces too)
    assert float(keep[rest].float().mean()) > 0.95
    assert 0.01 < info["dropped"] < 0.05
    # a looser vote keeps more
    keep3, _ = free_space_filter(d, room.cameras, min_views=3)
    assert bool((keep3 | ~keep).all()) and int(keep3.sum()) >= int(keep.sum())
    with pytest.raises(ValueError, match="tau"):
        free_space_filter(d, room.cameras, tau=1.5)
    with pytest.raises(ValueError, match="min_views"):
        free_space_filter(d, room.cameras, min_views=0)


def test_tto_lift_mask_hides_floaters_from_the_head_only(room):
    """free_space=True: the head's depth is NaN (not lifted) outside the mask; the reported lift
    depth is whole."""
    from voxeltto.model import VoxelTTOConfig
    from voxeltto.vfm import DA3Net

    torch.manual_seed(0)
    net = DA3Net(VoxelTTOConfig.preset("tiny").vfm)
    v = room.select(list(range(4)))
    res = run_tto(net, v.images, v.cameras, cfg=TTOConfig(steps=1, progress=False, free_space=True))
    assert res.lift_mask is not None and res.free_space is not None
    _, depth = res.lift_inputs()
    _, depth_h = res.head_inputs()
    assert torch.isfinite(depth).all()
    assert torch.equal(torch.isnan(depth_h), ~res.lift_mask)
    want, _ = free_space_filter(depth, res.cameras_lift)
    assert torch.equal(res.lift_mask, want)
