"""float64 gradcheck of both renderers, for every Gaussian parameter and every output map."""

from __future__ import annotations

import pytest
import torch

from voxeltto.core import Cameras, Gaussians, intrinsics_matrix
from voxeltto.render import render
from voxeltto.render.median import log_transmittance, median_depth

DT = torch.float64


def small_scene():
    """Four overlapping Gaussians at well separated depths (no order swaps, no threshold hits)."""
    means = torch.tensor([[0.0, 0.0, 4.0], [0.35, 0.1, 5.0], [-0.3, -0.2, 3.0], [0.1, 0.35, 6.0]], dtype=DT)
    quats = torch.tensor([[1.0, 0.1, -0.2, 0.05], [0.9, 0.3, 0.1, -0.2], [1.0, 0.0, 0.3, 0.1],
                          [0.8, -0.2, 0.2, 0.4]], dtype=DT)
    scales = torch.tensor([[0.30, 0.22, 0.15], [0.35, 0.25, 0.3], [0.15, 0.2, 0.12], [0.4, 0.3, 0.35]],
                          dtype=DT)
    opac = torch.tensor([0.9, 0.8, 0.7, 0.95], dtype=DT)
    g = torch.Generator().manual_seed(0)
    sh = torch.randn(4, 4, 3, generator=g, dtype=DT) * 0.3
    sh[:, 0] += 0.8
    K = intrinsics_matrix(*(torch.tensor(v, dtype=DT) for v in (30.0, 30.0, 6.0, 5.0)))
    cam = Cameras(torch.eye(4, dtype=DT)[None], K[None], 10, 12)
    return [means, quats, scales, opac, sh], cam


OUTPUTS = {"R": ["rgb", "alpha", "depth_expected", "depth"],
           "V": ["rgb", "alpha", "depth_expected", "median_t"]}
CASES = [(m, o) for m in "RV" for o in OUTPUTS[m]]


@pytest.mark.parametrize("impl", ["torch", "numba"])
@pytest.mark.parametrize("mode,output", CASES, ids=[f"{m}-{o}" for m, o in CASES])
def test_gradcheck_all_parameters(mode, output, impl):
    params, cam = small_scene()
    params = [p.clone().requires_grad_(True) for p in params]
    shape = getattr(render(Gaussians(*params), cam, mode=mode, impl=impl), output).shape
    wts = torch.randn(shape, generator=torch.Generator().manual_seed(1), dtype=DT)
    bg = torch.tensor([0.2, 0.3, 0.1], dtype=DT)

    def f(*ps):
        out = render(Gaussians(*ps), cam, mode=mode, background=bg, median_iters=20, impl=impl)
        return (getattr(out, output) * wts).sum()

    if mode == "V" and output == "median_t":
        out = render(Gaussians(*params), cam, mode=mode, impl=impl)
        assert out.valid.sum() >= 10, "scene must have valid median pixels"
    # every parameter must actually influence the output (a zero gradient would pass gradcheck)
    grads = torch.autograd.grad(f(*params), params, allow_unused=True)
    for name, gr in zip(["means", "quats", "scales", "opacities", "sh"], grads):
        if output in ("alpha", "depth_expected", "depth", "median_t") and name == "sh":
            continue
        assert gr is not None and gr.abs().sum() > 0, f"no gradient reaches {name}"
    # the full Jacobian of the weighted sum against central differences (about 20 s CPU for all cases)
    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_median_depth_function_gradcheck_and_root():
    g = torch.Generator().manual_seed(3)
    R, L = 5, 4
    alpha = (0.3 + 0.6 * torch.rand(R, L, generator=g, dtype=DT)).requires_grad_(True)
    prec = (2.0 + 10 * torch.rand(R, L, generator=g, dtype=DT)).requires_grad_(True)
    tstar = (2.0 + 3 * torch.rand(R, L, generator=g, dtype=DT)).requires_grad_(True)
    lo = torch.full((R,), 0.1, dtype=DT)
    hi = (tstar + 12 / prec.sqrt()).amax(-1).detach()
    for newton in (True, False):
        t = median_depth(alpha, prec, tstar, lo, hi, iters=60 if not newton else 20, newton=newton)
        lt = log_transmittance(t, alpha, prec, tstar)
        assert torch.allclose(lt, torch.full_like(lt, torch.log(torch.tensor(0.5, dtype=DT))), atol=1e-12)
    fn = lambda a, p, s: median_depth(a, p, s, lo, hi, iters=20)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (alpha, prec, tstar))


def test_median_single_gaussian_closed_form():
    # One Gaussian with peak alpha a: T(t) = sqrt(1 - G) before the peak, so the median is before
    # the peak where G = 3/4 (needs a >= 3/4), else after it where (1 - a)/sqrt(1 - G) = 1/2.
    for a in (0.9, 0.6):
        alpha = torch.tensor([[a]], dtype=DT)
        prec = torch.tensor([[4.0]], dtype=DT)
        ts = torch.tensor([[3.0]], dtype=DT)
        lo, hi = torch.tensor([0.5], dtype=DT), torch.tensor([9.0], dtype=DT)
        t = median_depth(alpha, prec, ts, lo, hi, iters=30)
        G = 0.75 if a >= 0.75 else 1 - 4 * (1 - a) ** 2
        u = (2 * torch.log(torch.tensor(a / G, dtype=DT)) / 4.0).sqrt()
        expect = 3.0 - u if a >= 0.75 else 3.0 + u
        assert abs(float(t) - float(expect)) < 1e-10
