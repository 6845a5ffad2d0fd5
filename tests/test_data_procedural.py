"""Procedural scenes: determinism, variety, exact cameras (depth reprojection + photometric warp)."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from voxeltto.core import backproject_depth, look_at_w2c
from voxeltto.data import make_scene, make_trajectory, procedural_views, render_views
from voxeltto.data.procedural import SCENE_KINDS, TRAJECTORY_KINDS, render_rays


def _warp(v, i, j):
    """Warp view j into view i through its depth: (visible fraction, colour errors, rel. depth errors)."""
    sl = slice(i, i + 1)
    pts = backproject_depth(v.depths[sl].double(), v.cameras.K[sl].double(), v.cameras.w2c[sl].double())[0]
    cj = v.cameras[j].to(dtype=torch.float64)
    uv, z = cj.project(pts.reshape(-1, 3))
    H, W = v.height, v.width
    uv, z = uv[0].reshape(H, W, 2), z[0].reshape(H, W)
    grid = torch.stack([2 * uv[..., 0] / W - 1, 2 * uv[..., 1] / H - 1], -1).float()[None]
    col = F.grid_sample(v.images[j : j + 1], grid, align_corners=False)[0]
    dep = F.grid_sample(v.depths[j : j + 1, None], grid, mode="nearest", align_corners=False)[0, 0]
    inb = (uv[..., 0] > 1) & (uv[..., 0] < W - 1) & (uv[..., 1] > 1) & (uv[..., 1] < H - 1) & (z > 0)
    inb &= v.depths[i] > 0
    rel = (dep - z.float()).abs() / z.float()
    vis = inb & (rel < 0.01)  # not occluded in view j
    return vis.float().mean().item(), (col - v.images[i]).abs().mean(0)[vis], rel[inb]


def test_deterministic_and_seed_dependent():
    a = procedural_views(3, 2, 24, 48, "room", "video")
    b = procedural_views(3, 2, 24, 48, "room", "video")
    c = procedural_views(4, 2, 24, 48, "room", "video")
    assert torch.equal(a.images, b.images) and torch.equal(a.depths, b.depths)
    assert torch.equal(a.cameras.w2c, b.cameras.w2c)
    assert (a.images - c.images).abs().mean() > 0.02


@pytest.mark.parametrize("kind", SCENE_KINDS)
@pytest.mark.parametrize("traj", TRAJECTORY_KINDS)
def test_every_kind_renders_sane_views(kind, traj):
    v = procedural_views(1, 3, 16, 32, kind, traj)
    assert v.images.shape == (3, 3, 16, 32) and v.depths.shape == (3, 16, 32)
    assert v.images.min() >= 0 and v.images.max() <= 1
    valid = v.depths > 0
    assert valid.float().mean() > 0.3  # most rays hit geometry
    if kind == "room":
        assert bool(valid.all())  # closed room: no sky
    assert v.depths[valid].min() > 0.3  # cameras never sit inside or against geometry
    assert v.images.std() > 0.05  # textured, not flat
    R = v.cameras.R.double()
    eye = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-5)


def test_depth_is_camera_z_of_the_hit():
    # a camera looking straight at the inside of the room's +z wall: z-depth is constant there
    scene = make_scene(0, "room")
    W, H, D = scene.meta["room_size"]
    cams = make_trajectory(scene, 1, "walk", 16, 32)
    eye = torch.tensor([[0.0, 1.5, 0.0]])
    cams.w2c = look_at_w2c(eye, eye + torch.tensor([[0.0, 0.0, 1.0]])).float()
    scene.primitives = scene.primitives[:1]  # walls only
    v = render_views(scene, cams)
    assert torch.allclose(v.depths, torch.full_like(v.depths, D / 2), atol=1e-4)


def _pair(seed, kind, traj, h, w):
    """Frames 10 and 11 of a 24-frame trajectory (only those two are rendered)."""
    scene = make_scene(seed, kind)
    return render_views(scene, make_trajectory(scene, 24, traj, h, w, seed=seed)[[10, 11]])


def test_depth_reprojects_into_neighbouring_frame():
    for kind in SCENE_KINDS:
        v = _pair(2, kind, "video", 48, 96)
        frac, _, rel = _warp(v, 0, 1)
        assert frac > 0.15
        assert rel.median() < 0.03, kind  # nearest-pixel depth lookup in view 1


def test_backprojected_points_lie_on_surfaces_seen_from_another_camera():
    # exact check: cast a ray from camera 1 to every point of view 0's depth; it must hit at
    # that point (visible) or before it (occluded), never behind it (the point would be in the air)
    for kind in SCENE_KINDS:
        scene = make_scene(4, kind)
        v = render_views(scene, make_trajectory(scene, 24, "video", 24, 48, seed=4)[[5, 7]])
        ok = v.depths[0] > 0
        pts = backproject_depth(v.depths[:1].double(), v.cameras.K[:1].double(), v.cameras.w2c[:1].double())[
            0
        ][ok]
        c1 = v.cameras.centers[1].double()
        dist = (pts - c1).norm(dim=-1)
        d = ((pts - c1) / dist[:, None]).float()
        _, t = render_rays(scene, c1.float().expand_as(d), d)
        assert bool((t <= dist * (1 + 1e-4) + 1e-4).all()), kind
        visible = (t - dist).abs() < 1e-3 * dist
        assert visible.float().mean() > 0.3, kind


def test_photometric_warp_error_small_and_sensitive_to_camera_error():
    # Lambertian shading: the neighbour's colour at the reprojected point matches
    v = _pair(5, "room", "walk", 72, 144)
    frac, err, _ = _warp(v, 0, 1)
    assert frac > 0.5
    assert err.median() < 0.005 and err.mean() < 0.01
    bad = copy.deepcopy(v)
    bad.cameras.K[1, 0, 2] += 1.5  # a 1.5-pixel principal point error must show
    _, err_bad, _ = _warp(bad, 0, 1)
    assert err_bad.mean() > 1.5 * err.mean()
    o = _pair(5, "outdoor", "video", 72, 144)
    _, err_o, _ = _warp(o, 0, 1)
    assert err_o.median() < 0.02


def test_frustum_culling_changes_nothing(monkeypatch):
    from voxeltto.data import procedural

    scene = make_scene(3, "outdoor")
    cams = make_trajectory(scene, 2, "walk", 20, 40, seed=3)
    a = render_views(scene, cams)
    monkeypatch.setattr(procedural.raycast, "_visible_primitives", lambda s, c: s.primitives)
    b = render_views(scene, cams)
    assert torch.equal(a.images, b.images) and torch.equal(a.depths, b.depths)


def test_cache_round_trip(tmp_path):
    a = procedural_views(7, 2, 16, 32, "object", "orbit", cache_dir=tmp_path)
    files = list(tmp_path.glob("*.safetensors"))
    assert len(files) == 1
    b = procedural_views(7, 2, 16, 32, "object", "orbit", cache_dir=tmp_path)
    assert torch.equal(a.images, b.images) and torch.equal(a.depths, b.depths)
    assert torch.equal(a.cameras.K, b.cameras.K) and b.names == a.names and b.meta["seed"] == 7


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="scene kind"):
        make_scene(0, "castle")
    s = make_scene(0, "object")
    with pytest.raises(ValueError, match="trajectory kind"):
        make_trajectory(s, 3, "teleport")
    with pytest.raises(ValueError, match="at least one"):
        make_trajectory(s, 0)


def test_batched_views_render_identically():
    scene = make_scene(2, "outdoor")
    cams = make_trajectory(scene, 3, "video", 12, 20, seed=2)
    a = render_views(scene, cams)
    b = render_views(scene, cams, views_per_batch=2)
    # same primitives, same formulas; only float rounding of differently shaped kernels may differ,
    # which can at most flip a silhouette pixel here and there
    img_diff = (a.images - b.images).abs().amax(1) > 1e-5
    dep_diff = (a.depths - b.depths).abs() > 1e-5 * a.depths.clamp_min(1)
    assert img_diff.float().mean() < 0.005 and dep_diff.float().mean() < 0.005


# --- the shaded style: shadows, highlights, exposure --------------------------------------------
def _ground_and_blocker(with_blocker=True):
    from voxeltto.data.procedural import Primitive, Scene

    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    grey = {"kind": "checker", "c1": [0.5] * 3, "c2": [0.5] * 3, "scale": 1.0, "angle": 0.0, "seed": 1,
            "detail": 0.0}
    prims = [Primitive("plane", [0.0, 0.0, 0.0], eye, [5.0, 0.0, 5.0], grey)]
    if with_blocker:
        prims.append(Primitive("box", [0.0, 1.0, 0.0], eye, [0.5, 0.1, 0.5], grey))
    return Scene("object", 3, prims, [([0.0, 1.0, 0.0], [0.6, 0.6, 0.6])], [0.2, 0.2, 0.2], None,
                 None, [0.0, 2.0, 3.0], [0.1, 0.1, 0.1], [0.0, 0.0, 0.0], (2.0, 3.0))


def test_shaded_casts_shadows_by_hand():
    """A point on the ground under a box, light straight above: flat = albedo (ambient + light),
    shaded = albedo * ambient only; a point outside the box's shadow is lit in both."""
    from voxeltto.data.procedural.raycast import _gloss, _shade

    sc = _ground_and_blocker()
    albedo = torch.full((2, 3), 0.5)
    n = torch.tensor([[0.0, 1.0, 0.0]] * 2)
    p = torch.tensor([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])  # under the box / in the open
    view = torch.nn.functional.normalize(torch.tensor([[0.3, 1.0, 0.2]] * 2), dim=1)
    flat = _shade(sc, albedo, n, p)
    shaded = _shade(sc, albedo, n, p, view, (0.0, 10.0))  # no highlight: shadows only
    torch.testing.assert_close(flat, torch.full((2, 3), 0.5 * (0.2 + 0.6)))
    torch.testing.assert_close(shaded[0], torch.full((3,), 0.5 * 0.2))  # in the box's shadow
    torch.testing.assert_close(shaded[1], flat[1])
    # highlights are view-dependent: the mirror direction of the light is brightest
    gl = (0.5, 20.0)
    up = torch.tensor([[0.0, 1.0, 0.0]])
    side = torch.nn.functional.normalize(torch.tensor([[1.0, 0.3, 0.0]]), dim=1)
    open_p, n1, a1 = p[1:], n[1:], albedo[1:]
    at_mirror = _shade(sc, a1, n1, open_p, up, gl)
    off_mirror = _shade(sc, a1, n1, open_p, side, gl)
    torch.testing.assert_close(at_mirror - flat[1:], torch.full((1, 3), 0.5 * 0.6))  # strength x light
    assert float((off_mirror - flat[1:]).max()) < 0.05
    s, e = _gloss(sc, 1)
    assert 0.0 <= s <= 0.6 and 4.0 <= e <= 80.0


def test_shaded_views_are_deterministic_and_keep_depth():
    flat = procedural_views(5, n_views=3, height=28, width=42, kind="outdoor")
    a = procedural_views(5, n_views=3, height=28, width=42, kind="outdoor", style="shaded")
    b = procedural_views(5, n_views=3, height=28, width=42, kind="outdoor", style="shaded")
    torch.testing.assert_close(a.images, b.images, rtol=0, atol=0)
    torch.testing.assert_close(a.depths, flat.depths, rtol=0, atol=0)  # geometry is the same scene
    assert a.meta["style"] == "shaded" and flat.meta["style"] == "flat"
    assert float((a.images - flat.images).abs().max()) > 0.05  # shadows / highlights / exposure
    with pytest.raises(ValueError, match="style"):
        procedural_views(5, n_views=2, height=28, width=42, style="glossy")
