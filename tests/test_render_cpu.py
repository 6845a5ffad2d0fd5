"""The compiled CPU renderers (``impl="numba"``) held to the PyTorch reference.

Fixture parity, float64 gradchecks and the robustness cases run for both implementations in
test_render_parity*.py, test_render_grad.py and test_render_robust.py; here: float32 gradients of
every output against the reference's autograd on random scenes, determinism across thread counts,
which implementation ``auto`` runs, and the fallback when numba cannot be imported.
"""

from __future__ import annotations

import pytest
import torch

from test_render_robust import camera, random_scene
from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import VoxelTTOWarning
from voxeltto.core.geometry import quat_to_rotmat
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
    with pytest.warns(VoxelTTOWarning, match="compiled CPU renderer is unavailable.*numba"):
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


def test_rendering_leaves_torch_thread_count_alone(fresh_python):
    # numba's OpenMP pool start resets libgomp's thread count, which torch shares; in a fresh
    # process (where the pool starts) the caller's setting must survive the first render
    last = fresh_python("import torch; torch.set_num_threads(1)\n"
                        "from test_render_robust import camera, random_scene\n"
                        "from voxeltto.render import render\n"
                        "for mode in 'VR':\n"
                        "    render(random_scene(20), camera(), mode=mode)\n"
                        "print(torch.get_num_threads())")
    assert last == "1"


def _edge_params(n, degree, seed):
    """float64 parameters with the rows the clamps and guards act on: a zero quaternion, a zero and
    a negative scale, opacities outside [0, 1], a non-finite mean, a Gaussian behind the camera."""
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    means = torch.randn(n, 3, generator=g, dtype=d) + torch.tensor([0.0, 0.0, 4.0], dtype=d)
    quats = torch.randn(n, 4, generator=g, dtype=d)
    scales = 0.3 * torch.randn(n, 3, generator=g, dtype=d)
    opac = 1.2 * torch.rand(n, generator=g, dtype=d) - 0.1
    sh = 0.5 * torch.randn(n, (degree + 2) ** 2, 3, generator=g, dtype=d)  # one band more than used
    quats[0] = 0.0
    scales[1, 0], scales[1, 1] = 0.0, -0.2
    means[2, 0] = float("nan")
    means[3, 2] = -1.0
    return means, quats, scales, opac, sh


@pytest.mark.parametrize("degree", [0, 1, 2])
@pytest.mark.parametrize("mode", ["R", "V"])
def test_compiled_per_gaussian_backward_matches_torch_autograd(mode, degree):
    # the hand-derived VJP of the per-Gaussian stage (cpu_project_vjp.vjp_r / vjp_v) against torch's
    # autograd of the reference's prepare_view (+ ewa_project for R), float64, random upstream
    # gradients on the rows the pixels read (zero on culled rows, as the pixel stage leaves them)
    import numpy as np

    from voxeltto.core.geometry import make_w2c
    from voxeltto.render import cpu_project_vjp
    from voxeltto.render.project import ewa_project, prepare_view

    n = 64
    params = [p.requires_grad_(True) for p in _edge_params(n, degree, seed=5 + degree)]
    w2c = make_w2c(quat_to_rotmat(torch.tensor([1.0, 0.1, -0.2, 0.05], dtype=torch.float64))[None],
                   torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64))[0]
    K = torch.tensor([[60.0, 0, 30], [0, 55, 26], [0, 0, 1]], dtype=torch.float64)
    vg = prepare_view(*params, w2c, near=0.01, far=1e10, sh_degree=degree)
    if mode == "V":
        outs = [vg.whiten.reshape(n, 9), vg.m0, vg.opacity[:, None], vg.color]
    else:
        means2d, _, conic = ewa_project(vg.mean_c, vg.cov_c, K, 60, 52)
        outs = [means2d, conic, vg.opacity[:, None], vg.color, vg.mean_c[:, 2:]]
    red = torch.randn(n, sum(o.shape[1] for o in outs), generator=torch.Generator().manual_seed(9),
                      dtype=torch.float64)
    red[~vg.keep] = 0.0
    assert int(vg.keep.sum()) >= 0.75 * n, "the scene must keep most rows"
    gouts = list(torch.split(red, [o.shape[1] for o in outs], dim=1))
    ref = torch.autograd.grad(outs, params, gouts)
    arrays = [p.detach().numpy() for p in params]
    if mode == "V":
        got = cpu_project_vjp.vjp_v(*arrays, degree, w2c.numpy(), red.numpy())
    else:
        got = cpu_project_vjp.vjp_r(*arrays, degree, w2c.numpy(), K.numpy(), 60, 52, red.numpy())
    for name, a, b in zip(FIELDS, ref, got):
        a = torch.nan_to_num(a)  # the non-finite row: torch's select gives 0 there too
        assert a.abs().max() > 0, f"no gradient reaches {name}"
        err = float((a - torch.from_numpy(np.asarray(b))).abs().max() / a.abs().max())
        assert err < 1e-10, f"{mode} degree {degree}: d/d{name} max relative error {err:.2e}"
    assert float(torch.from_numpy(got[4])[:, (degree + 1) ** 2:].abs().max()) == 0.0  # unused band


@pytest.mark.parametrize("mode", ["R", "V"])
def test_camera_gradients_match_the_reference(mode):
    # w2c / K requiring grad take the autograd route through the reference's per-Gaussian code
    gs = random_scene(120, seed=4, spread=1.0)
    cams = camera(n=1, h=24, w=28, seed=4)
    results = []
    for impl in ("torch", "numba"):
        w2c = cams.w2c.clone().requires_grad_(True)
        K = cams.K.clone().requires_grad_(True)
        params = [getattr(gs, f).clone().requires_grad_(True) for f in FIELDS]
        out = render(Gaussians(*params), Cameras(w2c, K, cams.height, cams.width), mode=mode, impl=impl,
                     median_iters=40)
        (out.rgb.sum() + out.depth.sum()).backward()
        results.append([w2c.grad, K.grad, params[0].grad])
    for name, a, b in zip(("w2c", "K", "means"), *results):
        assert a.abs().max() > 0, f"no gradient reaches {name}"
        rel = float((a - b).norm() / a.norm())
        assert rel <= 1e-3, f"{mode}: d/d{name} relative error {rel:.2e}"


def test_tile_lists_match_a_python_binning():
    # depth_order (radix sort) + bin_tiles (parallel over fixed chunks) against plain Python: every
    # tile's list holds the Gaussians whose box touches it, by key, ties by index
    import numpy as np

    from voxeltto.render import cpu_kernels

    rng = np.random.default_rng(0)
    n, w, h, tile = 3000, 100, 70, 16
    x0, y0 = rng.integers(0, w, n), rng.integers(0, h, n)
    boxes = np.stack([x0, np.minimum(x0 + rng.integers(-3, 40, n), w - 1), y0,
                      np.minimum(y0 + rng.integers(0, 25, n), h - 1)], 1).astype(np.int64)
    key = rng.integers(0, 50, n).astype(np.float64) * 0.37 - 5.0  # many ties, both signs
    key[:7] = [0.0, -0.0, 1e-300, -1e-300, 3e10, -3e10, 2.5]
    order = cpu_kernels.depth_order(cpu._nonempty(boxes), key)
    offsets, gids = cpu_kernels.bin_tiles(boxes, order, w, h, tile)
    tiles_x = (w + tile - 1) // tile
    lists = [[] for _ in range(len(offsets) - 1)]
    for g in sorted(range(n), key=lambda i: (float(key[i]), i)):
        a, b, c, d = boxes[g]
        for ty in range(c // tile, d // tile + 1):
            for tx in range(a // tile, b // tile + 1):
                if b >= a:
                    lists[ty * tiles_x + tx].append(g)
    assert sum(map(len, lists)) == len(gids) > n
    for t, want in enumerate(lists):
        assert gids[offsets[t]:offsets[t + 1]].tolist() == want


def test_vectorised_exp_of_the_median_loops():
    # the polynomial exp(-x) the median's vectorised loops use, against libm over its whole range
    import math

    import numpy as np

    from voxeltto.render.cpu_kernels import v_median as v

    x = np.linspace(0.0, v.FAR_E2, 4001)
    rel = max(abs(v._exp_neg(t) - math.exp(-t)) / math.exp(-t) for t in x)
    assert rel < 2e-12, rel


def test_pair_sort_is_the_stable_sort():
    # V's per-pixel sort (bucket pass + insertion, merge sort for clustered or non-finite keys)
    # against numpy's stable argsort: random, tied, clustered (one far outlier), all equal, +-inf
    import numpy as np

    from voxeltto.render.cpu_kernels import tiles as cpu_kernels

    rng = np.random.default_rng(3)
    cases = []
    for n in [0, 1, 2, 5, 16, 17, 40, 57, 64, 131, 300]:
        x = rng.standard_normal(n)
        cases += [x, np.round(x * 2) / 2, np.full(n, 0.25)]
        if n > 2:
            c = 1.0 + 1e-9 * rng.standard_normal(n)
            c[0] = 50.0  # an outlier: every other key in one bucket (the merge sort)
            cases.append(c)
            y = x.copy()
            y[1], y[2] = np.inf, -np.inf
            cases.append(y)
    for x in cases:
        n = len(x)
        key, idx = x.copy(), np.arange(n, dtype=np.int64) * 3
        cpu_kernels._sort_keys(key, idx, np.empty(n), np.empty(n, np.int64), np.empty(n + 1, np.int64), n)
        want = np.argsort(x, kind="stable")
        assert idx.tolist() == (want * 3).tolist()
        assert np.array_equal(key, x[want])
    x = rng.standard_normal(40)
    x[[3, 9]] = np.nan  # non-finite keys take the merge sort, as before this sort existed
    a, ai = x.copy(), np.arange(40, dtype=np.int64)
    b, bi = x.copy(), np.arange(40, dtype=np.int64)
    cpu_kernels._sort_keys(a, ai, np.empty(40), np.empty(40, np.int64), np.empty(41, np.int64), 40)
    cpu_kernels._merge_sort(b, bi, np.empty(40), np.empty(40, np.int64), 40)
    assert ai.tolist() == bi.tolist()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_v_backward_from_the_forward_pairs_matches_recomputing_them(monkeypatch, dtype):
    # the V backward reads the forward's sorted pairs (v_backward_saved); with the cap at 0 it
    # evaluates and sorts them again (v_backward). float64 pairs hold the forward's own values, so
    # the two agree to rounding; float32 pairs round t*, precision and q* to float32.
    from voxeltto.render import cpu_kernels

    gs = random_scene(300, seed=8, spread=1.2).to(dtype=dtype)
    cams = camera(n=1, h=40, w=44, seed=8).to(dtype=dtype)
    wts = {}
    runs = {}
    calls = {"saved": 0, "recompute": 0}
    real_saved, real_recompute = cpu_kernels.v_backward_saved, cpu_kernels.v_backward

    def counted(name, fn):
        def wrapper(*args):
            calls[name] += 1
            return fn(*args)
        return wrapper

    monkeypatch.setattr(cpu_kernels, "v_backward_saved", counted("saved", real_saved))
    monkeypatch.setattr(cpu_kernels, "v_backward", counted("recompute", real_recompute))
    for name, cap in (("saved", cpu_kernels.v.SAVED_MAX_BYTES), ("recompute", 0)):
        monkeypatch.setattr(cpu_kernels.v, "SAVED_MAX_BYTES", cap)
        out = {}
        for output in ("rgb", "alpha", "depth_expected", "median_t"):
            o, g, wts[output] = grads(gs, cams, "V", "numba", output, wts.get(output))
            out[output] = (o, g)
        runs[name] = out
    assert calls == {"saved": 4, "recompute": 4}
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for output, (o_s, g_s) in runs["saved"].items():
        o_r, g_r = runs["recompute"][output]
        assert torch.equal(o_s.rgb, o_r.rgb) and torch.equal(o_s.depth, o_r.depth)
        for name, a, b in zip(FIELDS, g_r, g_s):
            if name == "sh" and output != "rgb":
                continue
            assert a.norm() > 0, f"no gradient reaches {name}"
            rel = float((a - b).norm() / a.norm())
            assert rel <= tol, f"{output}: d/d{name} relative error {rel:.2e}"


def test_saved_pairs_fit_their_task_regions():
    # each prange task writes its tiles' sorted pairs one after the other inside its own region
    # (sized by the box pixels of its tiles); every pixel's pairs are its kept pairs in t* order
    import numpy as np

    from voxeltto.render import cpu_kernels, cpu_project
    from voxeltto.render.tiles import TILE

    gs = random_scene(400, seed=2, spread=1.2).to(dtype=torch.float64)
    cams = camera(n=1, h=50, w=60, seed=2).to(dtype=torch.float64)
    w, h = cams.width, cams.height
    K = cams.K[0].numpy()
    rows, boxes, conics = cpu_project.prepare_v(*(getattr(gs, f).numpy() for f in FIELDS), 1,
                                                cams.w2c[0].numpy(), K, 0.01, 1e10, w, h)
    offsets, gids = cpu_kernels.bin_tiles(boxes, cpu._nonempty(boxes), w, h, TILE)
    tiles_x = (w + TILE - 1) // TILE
    n_tasks = 3
    saved = cpu_kernels.v_saved_layout(offsets, gids, boxes, w, h, tiles_x, TILE, n_tasks, np.float64)
    kvec = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    out = cpu_kernels.v_forward(offsets, gids, boxes, conics, rows, kvec, 0.01, True, w, h, tiles_x, TILE,
                                n_tasks, saved)
    pairs, region, pix_start, pix_count = saved
    assert pix_count.sum() > 5 * w * h, "the scene must overlap"
    assert (pix_count >= out[:, 5]).all()  # kept >= composited
    for t in range(len(offsets) - 1):
        if offsets[t + 1] == offsets[t]:
            continue
        task = t % min(len(offsets) - 1, n_tasks)
        ox, oy = (t % tiles_x) * TILE, (t // tiles_x) * TILE
        pix = [y * w + x for y in range(oy, min(oy + TILE, h)) for x in range(ox, min(ox + TILE, w))]
        end = pix_start[pix[-1]] + pix_count[pix[-1]]
        assert region[task] <= pix_start[pix[0]] and end <= region[task + 1]
        for a, b in zip(pix[:-1], pix[1:]):
            assert pix_start[b] == pix_start[a] + pix_count[a]  # one after the other
        for i in pix:
            ts = pairs[pix_start[i]:pix_start[i] + pix_count[i], 1]
            assert (np.diff(ts) >= 0).all()  # in t* order
    # above the cap there is no layout (the backward then recomputes the pairs)
    import voxeltto.render.cpu_kernels.v as k

    cap = k.SAVED_MAX_BYTES
    try:
        k.SAVED_MAX_BYTES = int(pairs.shape[0] * 4 * 8) - 8
        assert k.v_saved_layout(offsets, gids, boxes, w, h, tiles_x, TILE, n_tasks, np.float64) is None
    finally:
        k.SAVED_MAX_BYTES = cap


def test_kept_pairs_share_one_budget_across_live_views(monkeypatch):
    # the V pairs kept for the backward count against SAVED_MAX_BYTES for all views whose graphs are
    # alive; a view beyond it recomputes its pairs in the backward, and the bytes are given back when
    # the graph is freed
    import gc

    from voxeltto.render import cpu_kernels

    gs = random_scene(300, seed=8, spread=1.2)
    cams = camera(n=1, h=40, w=44, seed=8)
    calls = {"saved": 0, "recompute": 0}
    for name, attr in (("saved", "v_backward_saved"), ("recompute", "v_backward")):
        real = getattr(cpu_kernels, attr)

        def wrapper(*args, _real=real, _name=name):
            calls[_name] += 1
            return _real(*args)
        monkeypatch.setattr(cpu_kernels, attr, wrapper)
    gc.collect()
    assert cpu._live_saved[0] == 0
    params = [getattr(gs, f).clone().requires_grad_(True) for f in FIELDS]
    first = render(Gaussians(*params), cams, mode="V", impl="numba")
    one = cpu._live_saved[0]
    assert one > 0
    monkeypatch.setattr(cpu_kernels.v, "SAVED_MAX_BYTES", one + one // 2)  # room for one view only
    second = render(Gaussians(*params), cams, mode="V", impl="numba")
    assert cpu._live_saved[0] == one
    (first.rgb.sum() + first.depth.sum() + second.rgb.sum() + second.depth.sum()).backward()
    assert calls == {"saved": 1, "recompute": 1}
    del first, second
    gc.collect()
    assert cpu._live_saved[0] == 0


def test_first_use_of_uncached_kernels_says_it_compiles(monkeypatch, capfd):
    """A new install's first render compiles the kernels for ~50 s: it says so, once per process;
    with the kernels in numba's cache (this process has rendered before) it says nothing."""
    from voxeltto.render import cpu

    args = _tiny_args()
    cpu.render_view_cpu(*args, mode="V", near=0.01, far=100.0, sh_degree=None)  # compiled and cached now
    assert cpu.uncached_kernels() == []
    capfd.readouterr()
    monkeypatch.setattr(cpu, "_COMPILE_NOTED", False)
    monkeypatch.setattr(cpu, "uncached_kernels", lambda: ["_bin_chunk"])
    for _ in range(2):
        cpu.render_view_cpu(*args, mode="V", near=0.01, far=100.0, sh_degree=None)
    err = capfd.readouterr().err
    assert err.count("note: compiling the CPU render kernels (1 not in numba's cache") == 1, err
    assert err.count("note: compiled the CPU render kernels in") == 1, err
    monkeypatch.setattr(cpu, "_COMPILE_NOTED", False)
    monkeypatch.setattr(cpu, "uncached_kernels", lambda: [])
    cpu.render_view_cpu(*args, mode="V", near=0.01, far=100.0, sh_degree=None)
    assert "compil" not in capfd.readouterr().err


def _tiny_args():
    n = 30
    gen = torch.Generator().manual_seed(3)
    means = torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=-1)
    scales = torch.rand(n, 3, generator=gen) * 0.1 + 0.02
    opac = torch.rand(n, generator=gen) * 0.8 + 0.1
    sh = torch.rand(n, 1, 3, generator=gen)
    w2c = torch.eye(4)
    K = torch.tensor([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]])
    return means, quats, scales, opac, sh, w2c, K, 32, 24


@pytest.mark.parametrize("iters", [4, 12])
def test_fixed_bisection_median_matches_the_reference_bisection(iters):
    """median_newton=False (the paper's fixed bisection steps): the compiled kernel takes the
    reference's halvings and interpolation, so the two agree; few steps stay visibly off the
    converged median, and its gradients still match the reference's."""
    gs = random_scene(120, seed=13, spread=1.0)
    cams = camera(n=2, h=24, w=28, seed=13)
    kw = dict(median_newton=False, median_iters=iters)
    ref, g_ref, wts = grads(gs, cams, "V", "torch", "median_t", **kw)
    got, g_got, _ = grads(gs, cams, "V", "numba", "median_t", wts, **kw)
    conv = render(gs, cams, mode="V", impl="numba")
    ok = got.valid & ref.valid
    assert ok.float().mean() > 0.3 and torch.equal(got.valid, ref.valid)
    err = float((got.median_t - ref.median_t).detach()[ok].abs().max())
    off = float((got.median_t - conv.median_t).detach()[ok].abs().max())
    assert err <= 1e-4 * float(ref.median_t[ok].abs().max()), err
    if iters == 4:
        assert off > 10 * max(err, 1e-7), (off, err)  # 4 halvings: not converged, and both say so
    for name, a, b in zip(FIELDS, g_ref, g_got):
        if name == "sh":
            continue
        rel = float((a - b).norm() / a.norm())
        assert rel <= 1e-3, f"d/d{name} relative error {rel:.2e}"
    with pytest.raises(ValueError, match="median_bisect"):
        cpu.render_view_cpu(gs.means, gs.quats, gs.scales, gs.opacities, gs.sh, cams.w2c[0], cams.K[0], 28,
                            24, mode="V", near=0.01, far=1e10, sh_degree=None, median_bisect=-1)
