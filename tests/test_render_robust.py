"""Culling, degenerate and non-finite inputs, conservative tile boxes, chunking, API checks."""

from __future__ import annotations

import math

import pytest
import torch

from voxeltto.core import Gaussians
from voxeltto.core.parity import parity_camera as camera
from voxeltto.core.parity import parity_scene as random_scene
from voxeltto.render import cpu_project, reference, render

IMPLS = ["torch", "numba"]  # the reference and the compiled CPU kernels: every case holds for both


def maps(out):
    m = {"rgb": out.rgb, "alpha": out.alpha, "depth": out.depth, "depth_expected": out.depth_expected}
    if out.mode == "V":
        m.update(median_t=out.median_t, valid=out.valid.to(out.rgb.dtype))
    return m


def assert_same(a, b, atol=1e-6):
    for k, v in maps(a).items():
        w = maps(b)[k]
        assert torch.allclose(v, w, atol=atol, rtol=1e-5), f"{k}: max diff {(v - w).abs().max():.3e}"


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", ["R", "V"])
def test_tile_boxes_are_conservative(mode, impl, monkeypatch):
    # Big, close, off-screen and camera-straddling Gaussians: tiled lists must give exactly the
    # image of a render where every Gaussian is listed in every tile.
    gs = random_scene(60, seed=1, spread=2.0, zmin=0.2, zmax=5.0)
    scales = gs.scales.clone()
    scales[:6] = torch.tensor([1.5, 0.1, 0.8])  # large flat ones, some reaching z = 0
    means = gs.means.clone()
    # level with the camera (reaching z = 0), beside, above, below it and just inside the frustum:
    # V's box is the image unless the frustum test proves the Gaussian invisible
    means[6:12] = torch.tensor([[1.5, 0.0, 0.15], [-1.5, 0.1, 0.2], [0.0, 1.4, 0.15], [0.1, -1.4, 0.25],
                                [0.3, 0.2, 0.15], [0.9, 0.0, 0.4]])
    scales[6:12] = 0.3
    gs = Gaussians(means, gs.quats, scales, gs.opacities, gs.sh)
    cam = camera()
    tiled = render(gs, cam, mode=mode, impl=impl, near=0.1)

    def full_box(*args, **kw):
        keep = args[3]
        n = keep.shape[0]
        w, h = cam.width, cam.height
        z = torch.zeros(n, dtype=torch.long)
        x1 = torch.where(keep, z + w - 1, z - 1)
        return z, x1, z.clone(), z + h - 1

    monkeypatch.setattr(reference, "box_r" if mode == "R" else "box_v", full_box)
    name, o_col = ("prepare_r", 5) if mode == "R" else ("prepare_v", 12)
    prepare = getattr(cpu_project, name)

    def full_box_compiled(*args):  # every kept Gaussian (opacity > 0 in its packed row) everywhere
        out = prepare(*args)
        rows, boxes = out[:2]
        kept = rows[:, o_col] > 0
        boxes[kept] = [0, cam.width - 1, 0, cam.height - 1]
        if mode == "V":
            out[2][:, 0] = 0.0  # no silhouette spans either (R has none)
        return out

    monkeypatch.setattr(cpu_project, name, full_box_compiled)
    dense = render(gs, cam, mode=mode, impl=impl, near=0.1)
    assert_same(tiled, dense)
    assert tiled.alpha.max() > 0.5


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", ["R", "V"])
def test_chunking_and_views_do_not_change_the_image(mode, impl):
    gs = random_scene(50, seed=2)
    cams = camera(n=2)
    full = render(gs, cams, mode=mode, impl=impl)
    tiny = render(gs, cams, mode=mode, impl=impl, chunk_elems=300)  # splits tiles into pixel ranges
    assert_same(full, tiny)
    for i in range(2):
        one = render(gs, cams[i], mode=mode, impl=impl)
        for k, v in maps(one).items():
            assert torch.allclose(v[0], maps(full)[k][i], atol=1e-6)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", ["R", "V"])
def test_background_and_sh_degree(mode, impl):
    gs = random_scene(30, seed=3)
    cam = camera()
    bg = torch.tensor([0.3, 0.6, 0.9])
    a = render(gs, cam, mode=mode, impl=impl)
    b = render(gs, cam, mode=mode, impl=impl, background=bg)
    expect = a.rgb + (1 - a.alpha)[:, None] * bg[None, :, None, None]
    assert torch.allclose(b.rgb, expect, atol=1e-6)
    # degree 0 equals rendering a copy whose higher bands are zero
    d0 = render(gs, cam, mode=mode, impl=impl, sh_degree=0)
    sh = gs.sh.clone()
    sh[:, 1:] = 0
    z = render(Gaussians(gs.means, gs.quats, gs.scales, gs.opacities, sh), cam, mode=mode, impl=impl)
    assert torch.allclose(d0.rgb, z.rgb, atol=1e-6)
    assert not torch.allclose(d0.rgb, a.rgb, atol=1e-3)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", ["R", "V"])
def test_culled_degenerate_and_nonfinite_inputs(mode, impl):
    base = random_scene(25, seed=4)
    bad_means = torch.tensor([[0.0, 0.0, -2.0],  # behind the camera
                              [0.1, 0.0, 0.005],  # between camera and near plane
                              [50.0, 0.0, 2.0],  # far off-screen
                              [math.nan, 0.0, 3.0],  # non-finite mean
                              [0.0, 0.2, 3.0],  # non-finite scale
                              [0.0, -0.2, 3.5],  # opacity 0
                              [0.0, 0.0, 2.0e6]])  # beyond far
    k = len(bad_means)
    scales = torch.full((k, 3), 0.3)
    scales[4, 1] = math.inf
    opac = torch.full((k,), 0.8)
    opac[5] = 0.0
    sh = torch.zeros(k, 4, 3)
    extra = Gaussians(bad_means, torch.tensor([[1.0, 0, 0, 0]]).expand(k, 4).clone(), scales, opac, sh)
    cam = camera()
    clean = render(base, cam, mode=mode, impl=impl, far=1e5)
    params = [torch.cat([getattr(base, f), getattr(extra, f)]).requires_grad_(True)
              for f in ("means", "quats", "scales", "opacities", "sh")]
    out = render(Gaussians(*params), cam, mode=mode, impl=impl, far=1e5)
    assert_same(out, clean)
    loss = sum(v.sum() for v in maps(out).values())
    grads = torch.autograd.grad(loss, params)
    for gr in grads:
        assert torch.isfinite(gr).all()
        assert (gr[len(base):] == 0).all(), "culled Gaussians get no gradient"


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", ["R", "V"])
def test_zero_scale_and_zero_quaternion_are_finite(mode, impl):
    gs = random_scene(20, seed=5)
    scales = gs.scales.clone()
    scales[0] = 0.0
    scales[1, 2] = 0.0  # a flat disc
    quats = gs.quats.clone()
    quats[2] = 0.0  # treated as the identity rotation
    params = [gs.means.clone(), quats, scales, gs.opacities.clone(), gs.sh.clone()]
    params = [p.requires_grad_(True) for p in params]
    out = render(Gaussians(*params), camera(), mode=mode, impl=impl)
    for v in maps(out).values():
        assert torch.isfinite(v).all()
    loss = sum(v.sum() for v in maps(out).values())
    for gr in torch.autograd.grad(loss, params):
        assert torch.isfinite(gr).all()
    # a disc (one zero scale) facing the camera still renders in both modes
    disc = Gaussians(torch.tensor([[0.0, 0.0, 3.0]]), torch.tensor([[1.0, 0, 0, 0]]),
                     torch.tensor([[0.5, 0.5, 0.0]]), torch.tensor([0.9]), torch.zeros(1, 1, 3))
    d = render(disc, camera(), mode=mode, impl=impl)
    assert d.alpha.max() > 0.8
    if mode == "V":
        assert d.valid.any() and torch.allclose(d.median_z[d.valid], torch.tensor(3.0), atol=1e-3)


def test_bad_arguments_raise():
    gs = random_scene(3)
    cam = camera()
    with pytest.raises(ValueError, match="mode"):
        render(gs, cam, mode="X")
    with pytest.raises(ValueError, match="near"):
        render(gs, cam, near=2.0, far=1.0)
    with pytest.raises(ValueError, match="background"):
        render(gs, cam, background=torch.zeros(4))
    with pytest.raises(ValueError, match="impl"):
        render(gs, cam, impl="cuda")
    with pytest.raises(ValueError, match="median_iters"):
        render(gs, cam, mode="V", median_iters=-1)


@pytest.mark.parametrize("impl", IMPLS)
def test_v_median_matches_dense_bisection_in_float64(impl):
    # Independent check of the median: float64 bisection (200 halvings) of the full product over
    # all Gaussians, evaluated by brute force per pixel from the covariance inverse.
    gs = random_scene(12, seed=6, dtype=torch.float64, spread=0.6)
    gs = Gaussians(gs.means, gs.quats, gs.scales * 2, gs.opacities.clamp_min(0.5), gs.sh)
    cam = camera(dtype=torch.float64, h=8, w=10)
    out = render(gs, cam, mode="V", near=0.1, impl=impl)
    assert out.valid.sum() > 10
    d = cam.camera_dirs()[0].reshape(-1, 3)
    A = torch.linalg.inv(gs.covariances())
    mu = gs.means
    a = torch.einsum("pi,nij,pj->pn", d, A, d)
    b = torch.einsum("pi,nij,nj->pn", d, A, mu)
    ts = b / a
    q = torch.einsum("ni,nij,nj->n", mu, A, mu)[None] - b * b / a
    alpha = (gs.opacities[None] * torch.exp(-0.5 * q)).clamp_max(0.99)
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))

    def logT(t):
        u = t[:, None] - ts
        G = alpha * torch.exp(-0.5 * a * u * u)
        return torch.where(u > 0, torch.log1p(-alpha) - 0.5 * torch.log1p(-G), 0.5 * torch.log1p(-G)).sum(-1)

    lo = 0.1 / d[:, 2]
    hi = torch.full_like(lo, 100.0)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        pos = logT(mid) > math.log(0.5)
        lo, hi = torch.where(pos, mid, lo), torch.where(pos, hi, mid)
    valid = out.valid[0].reshape(-1)
    got = out.median_t[0].reshape(-1)
    assert torch.allclose(got[valid], lo[valid], rtol=1e-10, atol=1e-10)
    expect_valid = torch.log1p(-alpha).sum(-1) < math.log(0.5)
    assert torch.equal(valid, expect_valid)
