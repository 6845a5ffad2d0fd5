"""Gaussians dataclass and SH evaluation in the 3DGS convention."""

from __future__ import annotations

import pytest
import torch

from voxeltto.core import Gaussians, eval_sh, quat_to_rotmat, rgb_to_sh, sh_to_rgb
from voxeltto.core.sh import sh_basis


def make_gaussians(n=5, degree=2, seed=0, dtype=torch.float64) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g, dtype=dtype),
        quats=torch.randn(n, 4, generator=g, dtype=dtype),
        scales=0.1 + torch.rand(n, 3, generator=g, dtype=dtype),
        opacities=torch.rand(n, generator=g, dtype=dtype),
        sh=torch.randn(n, (degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.3,
    )


def test_covariance_is_R_S2_Rt_and_ignores_quaternion_norm():
    gs = make_gaussians()
    cov = gs.covariances()
    R = quat_to_rotmat(gs.quats)
    for i in range(len(gs)):
        expect = R[i] @ torch.diag(gs.scales[i] ** 2) @ R[i].T
        assert torch.allclose(cov[i], expect, atol=1e-12)
    gs2 = Gaussians(gs.means, 7.0 * gs.quats, gs.scales, gs.opacities, gs.sh)
    assert torch.allclose(gs2.covariances(), cov, atol=1e-12)
    # eigenvalues are the squared scales
    ev = torch.linalg.eigvalsh(cov)
    assert torch.allclose(ev, (gs.scales ** 2).sort(dim=-1).values, atol=1e-12)


def test_sh_basis_matches_fixture_formula():
    """Basis order and signs as written in the render fixtures' README (3DGS convention)."""
    d = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    x, y, z = d.unbind(-1)
    C0, C1 = 0.28209479177387814, 0.4886025119029199
    C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
          0.5462742152960396]
    expect = torch.stack([torch.full_like(x, C0), -C1 * y, C1 * z, -C1 * x, C2[0] * x * y, C2[1] * y * z,
                          C2[2] * (2 * z * z - x * x - y * y), C2[3] * x * z, C2[4] * (x * x - y * y)], -1)
    assert torch.allclose(sh_basis(d, 2), expect, atol=1e-15)


def test_sh_degree3_basis_is_orthonormal():
    """Monte-Carlo orthonormality of the real SH basis up to degree 3 (sign-independent check)."""
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(400_000, 3, generator=g, dtype=torch.float64), dim=-1)
    Y = sh_basis(d, 3)
    gram = 4 * torch.pi * (Y.T @ Y) / d.shape[0]
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=2e-2)


def test_eval_sh_dc_round_trip_and_clamp():
    rgb = torch.rand(10, 3, dtype=torch.float64)
    dc = rgb_to_sh(rgb)
    assert torch.allclose(sh_to_rgb(dc), rgb)
    d = torch.nn.functional.normalize(torch.randn(10, 3, dtype=torch.float64), dim=-1)
    assert torch.allclose(eval_sh(dc[:, None], d), rgb, atol=1e-12)
    neg = torch.full((1, 1, 3), -10.0, dtype=torch.float64)
    assert torch.equal(eval_sh(neg, d[:1]), torch.zeros(1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="degree"):
        eval_sh(dc[:, None], d, degree=1)


def test_colors_view_dependence_uses_direction_to_mean():
    gs = make_gaussians(n=3, degree=1)
    cam = torch.tensor([0.0, 0.0, -5.0], dtype=torch.float64)
    d = torch.nn.functional.normalize(gs.means - cam, dim=-1)
    assert torch.allclose(gs.colors(cam), eval_sh(gs.sh, d), atol=1e-12)


def test_select_cat_to():
    a = make_gaussians(n=4, degree=2)
    b = make_gaussians(n=3, degree=0, seed=1)
    c = Gaussians.cat([a, b])
    assert len(c) == 7 and c.sh_degree == 2
    assert torch.equal(c.sh[4:, 1:], torch.zeros(3, 8, 3, dtype=torch.float64))
    sub = c.select(torch.tensor([0, 5]))
    assert torch.equal(sub.means[1], b.means[1])
    assert c.to(dtype=torch.float32).dtype == torch.float32


def test_bad_gaussians_raise():
    gs = make_gaussians()
    with pytest.raises(ValueError, match="rows"):
        Gaussians(gs.means, gs.quats[:2], gs.scales, gs.opacities, gs.sh)
    with pytest.raises(ValueError, match="SH"):
        Gaussians(gs.means, gs.quats, gs.scales, gs.opacities, gs.sh[:, :5])
    with pytest.raises(ValueError, match="degenerate"):
        Gaussians(gs.means, torch.zeros_like(gs.quats), gs.scales, gs.opacities, gs.sh).validate()
    with pytest.raises(ValueError, match="non-finite"):
        Gaussians(gs.means * float("nan"), gs.quats, gs.scales, gs.opacities, gs.sh).validate()
    with pytest.raises(ValueError, match="opacities"):
        Gaussians(gs.means, gs.quats, gs.scales, gs.opacities + 2, gs.sh).validate()
