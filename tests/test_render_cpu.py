"""The compiled CPU renderers (``impl="numba"``) held to the PyTorch reference.

Fixture parity, float64 gradchecks and the robustness cases run for both implementations in
test_render_parity*.py, test_render_grad.py and test_render_robust.py; here: float32 gradients of
every output against the reference's autograd on random scenes, determinism across thread counts,
which implementation ``auto`` runs, and the fallback when numba cannot be imported.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from test_render_robust import camera, random_scene
from voxeltto.core import Gaussians
from voxeltto.render import api, cpu, render

FIELDS = ("means", "quats", "scales", "opacities", "sh")
OUTPUTS = {"R": ("rgb", "alpha", "depth_expected", "depth"),
           "V": ("rgb", "alpha", "depth_expected", "median_t")}


def grads(gs, cams, mode, impl, output, wts=None, **kw):
    params = [getattr(gs, f).clone().requires_grad_(True) for f in FIELDS]
    bg = torch.tensor([0.1, 0.2, 0.3])
    out = render(Gaussians(*params), cams, mode=mode, impl=impl, background=bg, **kw)
    val = getattr(out, output)
    if wts is None:
        wts = torch.randn(val.shape, generator=torch.Generator().manual_seed(7))
    (val * wts).sum().backward()
    return out, [p.grad for p in params], wts


@pytest.mark.parametrize("seed", [11, 12])
@pytest.mark.parametrize("mode,output", [(m, o) for m in "RV" for o in OUTPUTS[m]])
def test_float32_gradients_match_the_reference(mode, output, seed):
    # 120 overlapping Gaussians seen by two cameras; the reference's median uses 40 Newton-bisection
    # steps so both solvers are converged. Relative error of each parameter's whole gradient.
    gs = random_scene(120, seed=seed, spread=1.0)
    cams = camera(n=2, h=24, w=28, seed=seed)
    ref, g_ref, wts = grads(gs, cams, mode, "torch", output, median_iters=40)
    got, g_got, _ = grads(gs, cams, mode, "numba", output, wts)
    assert ref.impl == "torch" and got.impl == "numba"
    if mode == "V":
        assert got.valid.float().mean() > 0.3, "the scene must have median pixels"
    for name, a, b in zip(FIELDS, g_ref, g_got):
        if name == "sh" and output != "rgb":
            assert a is None or a.abs().max() == 0
            continue
        scale = a.norm()
        assert scale > 0, f"no gradient reaches {name}"
        rel = float((a - b).norm() / scale)
        assert rel <= 1e-3, f"{mode} {output}: d/d{name} relative error {rel:.2e}"


@pytest.mark.parametrize("mode", ["R", "V"])
def test_same_bits_for_any_thread_count(mode):
    gs = random_scene(300, seed=3, spread=1.2)
    cams = camera(n=1, h=40, w=44, seed=3)
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            out, g, _ = grads(gs, cams, mode, "numba", "depth")
            results.append((out, g, cpu.set_threads()))
    finally:
        torch.set_num_threads(threads)
    assert results[0][2] == 1  # the kernels follow torch's thread count
    base_out, base_g, _ = results[0]
    for out, g, _ in results[1:]:
        assert torch.equal(out.rgb, base_out.rgb) and torch.equal(out.depth, base_out.depth)
        for a, b in zip(base_g, g):
            assert torch.equal(a, b)


def test_auto_runs_the_compiled_path_on_cpu():
    gs = random_scene(20)
    for mode in "RV":
        assert render(gs, camera(), mode=mode).impl == "numba"
        assert render(gs, camera(), mode=mode, impl="torch").impl == "torch"


def test_auto_falls_back_with_one_warning(monkeypatch):
    monkeypatch.setattr(cpu, "AVAILABLE", False)
    monkeypatch.setattr(cpu, "IMPORT_ERROR", ImportError("No module named 'numba'"))
    monkeypatch.setattr(api, "_warned_fallback", False)
    gs = random_scene(20)
    with pytest.warns(RuntimeWarning, match="compiled CPU renderer is unavailable.*numba"):
        out = render(gs, camera(), mode="V")
    assert out.impl == "torch"
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert render(gs, camera(), mode="R").impl == "torch"  # warned once only
    with pytest.raises(ValueError, match="needs numba"):
        render(gs, camera(), impl="numba")


def test_empty_and_fully_culled_scenes():
    z = torch.zeros
    empty = Gaussians(z(0, 3), z(0, 4), z(0, 3), z(0), z(0, 1, 3))
    behind = random_scene(10, zmin=-5.0, zmax=-1.0)
    for gs in (empty, behind):
        for mode, impl in ((m, i) for m in "RV" for i in ("torch", "numba")):
            out = render(gs, camera(), mode=mode, impl=impl)
            assert out.impl == impl
            assert (out.alpha == 0).all() and (out.rgb == 0).all() and (out.n_contrib == 0).all()
            if mode == "V":
                assert not out.valid.any()


def test_rendering_leaves_torch_thread_count_alone():
    # numba's OpenMP pool start resets libgomp's thread count, which torch shares; in a fresh
    # process (where the pool starts) the caller's setting must survive the first render
    import subprocess
    import sys

    here = str(Path(__file__).parent)
    code = (f"import torch, sys; sys.path.insert(0, {here!r}); torch.set_num_threads(1)\n"
            "from test_render_robust import camera, random_scene\n"
            "from voxeltto.render import render\n"
            "render(random_scene(20), camera(), mode='V'); render(random_scene(20), camera(), mode='R')\n"
            "print(torch.get_num_threads())")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip().splitlines()[-1] == "1"
