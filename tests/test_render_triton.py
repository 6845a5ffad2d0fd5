"""The fused Triton kernels (R: forward and backward; V: median depth forward and backward)
against the PyTorch reference, on the CPU under TRITON_INTERPRET=1."""

from __future__ import annotations

import importlib
import os
import sys

# Triton reads the flag when triton.language is imported, when a kernel is defined and when it
# runs, so it is set before the first import of triton in this process (nothing else in the
# project uses triton; on a CUDA machine set TRITON_INTERPRET=0 to test the compiled kernels).
_TRITON_WAS_IMPORTED = "triton" in sys.modules
os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

triton = pytest.importorskip("triton")

from test_render_robust import camera, random_scene  # noqa: E402
from voxeltto.core import Gaussians  # noqa: E402
from voxeltto.core.parity import TRITON_R, TRITON_R_GRAD, TRITON_V, TRITON_V_GRAD  # noqa: E402
from voxeltto.render import render  # noqa: E402
from voxeltto.render import triton_r as _tr  # noqa: E402
from voxeltto.render import triton_v as _tv  # noqa: E402

if os.environ["TRITON_INTERPRET"] == "1" and not _tr.INTERPRET and not _TRITON_WAS_IMPORTED:
    _tr = importlib.reload(_tr)
    _tv = importlib.reload(_tv)

needs_backend = pytest.mark.skipif(not (_tr.INTERPRET or torch.cuda.is_available()),
                                   reason="needs CUDA or TRITON_INTERPRET=1")


def _params(seed):
    gs = random_scene(30, seed=seed, spread=1.0)
    return [p.clone().requires_grad_(True) for p in (gs.means, gs.quats, gs.scales, gs.opacities, gs.sh)]


@needs_backend
@pytest.mark.parametrize("seed", [0, 1])
def test_triton_matches_reference_outputs_and_gradients(seed):
    cam = camera(h=20, w=35)  # 3 x 2 tiles, partial tiles on both edges
    bg = torch.tensor([0.1, 0.2, 0.3])
    outs, grads = {}, {}
    wts = None
    for impl in ("torch", "triton"):
        params = _params(seed)
        out = render(Gaussians(*params), cam, mode="R", background=bg, impl=impl)
        if wts is None:
            g = torch.Generator().manual_seed(5)
            wts = [torch.randn(out.rgb.shape, generator=g), torch.randn(out.alpha.shape, generator=g),
                   torch.randn(out.depth_expected.shape, generator=g)]
        loss = (out.rgb * wts[0]).sum() + (out.alpha * wts[1]).sum() + (out.depth_expected * wts[2]).sum()
        grads[impl] = torch.autograd.grad(loss, params)
        outs[impl] = out
    a, b = outs["torch"], outs["triton"]
    assert a.alpha.max() > 0.5
    for k in ("rgb", "alpha", "depth_expected", "depth"):
        assert torch.allclose(getattr(a, k), getattr(b, k), atol=TRITON_R.atol, rtol=TRITON_R.rtol), k
    assert torch.equal(a.n_contrib, b.n_contrib)
    for name, ga, gb in zip(["means", "quats", "scales", "opacities", "sh"], grads["torch"], grads["triton"]):
        scale = ga.abs().max()
        assert scale > 0, name
        diff = (ga - gb).abs().max()
        assert diff <= TRITON_R_GRAD * scale + 1e-6, f"{name}: {diff:.3e} of {scale:.3e}"


@needs_backend
def test_triton_terminates_like_the_reference():
    # a stack of nearly opaque Gaussians on one ray: the 1e-4 rule must cut the list identically
    k = 6
    means = torch.tensor([[0.0, 0.0, 2.0 + 0.5 * i] for i in range(k)])
    gs = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(k, 1), torch.full((k, 3), 0.4),
                   torch.full((k,), 0.98), torch.randn(k, 1, 3, generator=torch.Generator().manual_seed(0)))
    cam = camera(h=16, w=16)
    a = render(gs, cam, mode="R", impl="torch")
    b = render(gs, cam, mode="R", impl="triton")
    solid = a.alpha > 0.999
    assert (a.n_contrib[solid] < k).any()  # termination happened somewhere
    assert torch.equal(a.n_contrib, b.n_contrib)
    assert torch.allclose(a.rgb, b.rgb, atol=TRITON_R.atol)


@needs_backend
def test_triton_v_median_matches_reference():
    # small on purpose: the interpreter walks every tile list once per bisection step
    gs = random_scene(10, seed=3, spread=0.5)
    gs = Gaussians(gs.means, gs.quats, gs.scales * 2.0, gs.opacities.clamp_min(0.5), gs.sh)
    cam = camera(h=20, w=22)
    wts = torch.randn(1, 20, 22, generator=torch.Generator().manual_seed(2))
    res = {}
    for impl in ("torch", "triton"):
        params = [p.clone().requires_grad_(True) for p in (gs.means, gs.quats, gs.scales, gs.opacities)]
        out = render(Gaussians(*params, gs.sh), cam, mode="V", impl=impl, near=0.1, median_iters=24)
        loss = (out.median_t * wts).sum()
        res[impl] = (out, torch.autograd.grad(loss, params))
    (a, ga), (b, gb) = res["torch"], res["triton"]
    assert a.valid.sum() >= 20
    assert torch.equal(a.valid, b.valid)
    assert torch.allclose(a.median_t, b.median_t, rtol=TRITON_V.rtol, atol=TRITON_V.atol)
    assert torch.allclose(a.rgb, b.rgb)
    for name, x, y in zip(["means", "quats", "scales", "opacities"], ga, gb):
        scale = x.abs().max()
        assert scale > 0, name
        diff = (x - y).abs().max()
        assert diff <= TRITON_V_GRAD * scale + 1e-6, f"{name}: {diff:.3e} of {scale:.3e}"
