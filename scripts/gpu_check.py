"""One-shot GPU check: parity of the CUDA paths against their references, then quick timings.

    bash scripts/gpu_check.sh                      # one CUDA GPU, < 8 min; writes gpu_check.md
    .venv/bin/python scripts/gpu_check.py --out report.md
    .venv/bin/python scripts/gpu_check.py --dry-run-cpu   # every code path on the CPU, tiny sizes

Sections of the one Markdown table it writes (stdout, ``--out``, and ``$OUT/`` when set):

* device: GPU name, torch / CUDA / triton / spconv versions.
* render: ``impl="triton"`` against the PyTorch reference (``impl="torch"``) on CUDA tensors:
  R forward maps (rgb, alpha, depth) and the gradients of every Gaussian parameter; V median
  depth forward and its gradient. The scenes and tolerances are those of
  ``tests/test_render_triton.py`` (which runs the kernels under ``TRITON_INTERPRET=1``), plus one
  larger scene per mode on the GPU held to the same tolerances.
* sparse: the spconv backend against the torch backend (forward and backward) for the layer stack
  of ``tests/test_sparse.py`` (same tolerances; on the GPU also at ~50 k voxels) and a 3-level
  sparse U-Net (max |d| / max |reference|).
* vfm: the backbone under bf16 autocast against float32 on the same inputs (random weights).
* timing: ``bench/render.py``, ``bench/head.py``, ``bench/vfm.py``, ``bench/tto.py`` at small
  settings, each a subprocess with a timeout inside one overall time budget (never gating).

The last line is ``GPU CHECK: PASS`` when every parity check passed (exit 0), else
``GPU CHECK: FAIL`` (exit 1; exit 2 without CUDA); SKIPs are listed above it. Only after a pass on a GPU may
``render(impl="auto")`` pick Triton on CUDA. TF32 is switched off for the parity checks, so the
references are true float32. ``--dry-run-cpu`` runs the same code on the CPU (Triton under its
interpreter, spconv's CPU kernels, the VFM float32 against itself, benches at tiny sizes): it
tests this script, not the GPU.
"""

from __future__ import annotations

import os
import sys

# Triton reads TRITON_INTERPRET when triton.language is imported, so it is fixed before any import
# that could pull triton in: the interpreter for the CPU dry run, the compiled kernels otherwise.
DRY = "--dry-run-cpu" in sys.argv[1:]
os.environ["TRITON_INTERPRET"] = "1" if DRY else "0"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import datetime  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from voxeltto.core import parity  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

GATING = ("PASS", "FAIL", "ERROR")  # statuses of parity checks; ERROR (an exception) counts as FAIL
# a parity check's sections; the rest (device, timing) report only
PARITY_SECTIONS = ("render", "sparse", "vfm")


@dataclass
class Row:
    section: str
    check: str
    value: str
    status: str  # PASS / FAIL / ERROR / SKIP / INFO / OK / TIMEOUT


class Report:
    def __init__(self) -> None:
        self.rows: list[Row] = []
        self.raw: list[tuple[str, str]] = []  # (title, captured text) appended after the table
        self.t0 = time.perf_counter()

    def add(self, section: str, check: str, value: str, status: str) -> None:
        self.rows.append(Row(section, check, value, status))
        print(f"[{time.perf_counter() - self.t0:6.1f}s] {status:7s} {section} / {check}: {value}", flush=True)

    def failed(self) -> list[Row]:
        return [r for r in self.rows if r.section in PARITY_SECTIONS and r.status in ("FAIL", "ERROR")]

    def passed(self) -> bool:
        gated = [r for r in self.rows if r.section in PARITY_SECTIONS and r.status in GATING]
        return bool(gated) and not self.failed()

    def markdown(self, title: str) -> str:
        def cell(s: str) -> str:
            return str(s).replace("|", "\\|").replace("\n", " ")

        out = [f"# {title}", "",
               "| section | check | result | status |", "|---|---|---|---|"]
        out += [f"| {cell(r.section)} | {cell(r.check)} | {cell(r.value)} | **{r.status}** |"
                if r.status in ("FAIL", "ERROR") else
                f"| {cell(r.section)} | {cell(r.check)} | {cell(r.value)} | {r.status} |" for r in self.rows]
        for name, text in self.raw:
            out += ["", f"{name}:", "", "```", text.rstrip(), "```"]
        skips = [r for r in self.rows if r.status in ("SKIP", "TIMEOUT")]
        out += [""]
        if skips:
            listed = "; ".join(f"{r.section} / {r.check} ({r.value})" for r in skips)
            out += [f"Skipped / incomplete: {listed}", ""]
        bad = self.failed()
        if bad:
            out += ["Failed: " + "; ".join(f"{r.section} / {r.check}" for r in bad), ""]
        out += [f"Total wall time {time.perf_counter() - self.t0:.0f} s.", "",
                f"GPU CHECK: {'PASS' if self.passed() else 'FAIL'}"]
        return "\n".join(out) + "\n"


def guarded(rep: Report, section: str, check: str):
    """Decorator: run a check, turning an exception into an ERROR row (which fails the check)."""

    def wrap(fn):
        def run(*a, **k):
            try:
                return fn(*a, **k)
            except Exception as e:  # every failure must end up in the report
                tb = traceback.format_exc(limit=-3)
                print(tb, file=sys.stderr)
                status = "ERROR" if section in PARITY_SECTIONS else "SKIP"
                rep.add(section, check, f"{type(e).__name__}: {str(e)[:300]}", status)
                return None

        return run

    return wrap


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def fmt(x: float) -> str:
    return f"{x:.2e}"


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


# --------------------------------------------------------------------------------------------------
# 1. device
# --------------------------------------------------------------------------------------------------

def spconv_status(dev: torch.device) -> tuple[bool, str]:
    """(usable on ``dev``, version or the reason it is not)."""
    try:
        import spconv
        import spconv.pytorch  # noqa: F401
    except Exception as e:  # any import problem means: not usable
        return False, f"not importable ({type(e).__name__}: {e})"
    version = getattr(spconv, "__version__", "?")
    if dev.type == "cuda":
        try:
            from spconv.cppconstants import CPU_ONLY_BUILD
        except ImportError:
            CPU_ONLY_BUILD = False
        if CPU_ONLY_BUILD:
            return False, f"{version} is a CPU-only build (pip install spconv-cu126)"
    return True, version


def check_device(rep: Report, dev: torch.device) -> None:
    if dev.type == "cuda":
        p = torch.cuda.get_device_properties(dev)
        rep.add("device", "GPU", f"{torch.cuda.get_device_name(dev)} ({p.total_memory / 2**30:.0f} GiB, "
                f"sm_{p.major}{p.minor})", "INFO")
        rep.add("device", "CUDA (torch build)", str(torch.version.cuda), "INFO")
    else:
        rep.add("device", "GPU", f"none: --dry-run-cpu on {platform.processor() or platform.machine()} "
                f"({os.cpu_count()} cores); tests this script only", "INFO")
    rep.add("device", "torch", torch.__version__, "INFO")
    try:
        import triton

        tv = f"{triton.__version__} (TRITON_INTERPRET={os.environ['TRITON_INTERPRET']})"
    except Exception as e:
        tv = f"not importable ({type(e).__name__})"
    rep.add("device", "triton", tv, "INFO")
    sp = spconv_status(dev)[1]
    try:
        from spconv import constants

        sp += f" (SPCONV_ALLOW_TF32={constants.SPCONV_ALLOW_TF32})"
    except Exception:  # older or absent spconv: the version line says enough
        pass
    rep.add("device", "spconv", sp, "INFO")
    rep.add("device", "python", platform.python_version(), "INFO")


# --------------------------------------------------------------------------------------------------
# 2. renderer: Triton kernels vs the PyTorch reference
# --------------------------------------------------------------------------------------------------

# the tests' tolerances and scenes (voxeltto.core.parity), not copies
R_ATOL, R_RTOL, R_GRAD = parity.TRITON_R.atol, parity.TRITON_R.rtol, parity.TRITON_R_GRAD
V_ATOL, V_RTOL, V_GRAD = parity.TRITON_V.atol, parity.TRITON_V.rtol, parity.TRITON_V_GRAD
NAMES = ["means", "quats", "scales", "opacities", "sh"]


def _close(a: torch.Tensor, b: torch.Tensor, atol: float, rtol: float) -> tuple[bool, float]:
    """torch.allclose(a, b, atol, rtol) and the max |a - b|."""
    a, b = a.detach(), b.detach()
    return bool(torch.allclose(a, b, atol=atol, rtol=rtol)), float((a - b).abs().max()) if a.numel() else 0.0


def _grad_check(ga, gb, tol: float, names) -> tuple[bool, str]:
    """Each |g_torch - g_triton| max <= tol * max|g_torch| + 1e-6 (the tests' rule)."""
    ok, parts = True, []
    for name, x, y in zip(names, ga, gb):
        scale = float(x.abs().max())
        diff = float((x - y).abs().max())
        good = scale > 0 and diff <= tol * scale + 1e-6
        ok &= good
        parts.append(f"{name} {fmt(diff / scale if scale > 0 else math.inf)}" + ("" if good else " (!)"))
    return ok, "max|dg|/max|g|: " + ", ".join(parts)


def _medium_camera(n: int, h: int, w: int, seed: int):
    """n cameras looking down +z (the test scenes' layout) with a centred principal point."""
    from voxeltto.core import Cameras, intrinsics_matrix, make_w2c, quat_to_rotmat

    g = torch.Generator().manual_seed(seed)
    f = 0.9 * w
    K = intrinsics_matrix(*(torch.tensor(v) for v in (f, f, w / 2, h / 2)))
    Rs, ts = [torch.eye(3)], [torch.zeros(3)]
    for _ in range(n - 1):
        Rs.append(quat_to_rotmat(torch.tensor([1.0, 0, 0, 0]) + 0.05 * torch.randn(4, generator=g)))
        ts.append(0.1 * torch.randn(3, generator=g))
    return Cameras(make_w2c(torch.stack(Rs), torch.stack(ts)), K.expand(n, 3, 3).clone(), h, w)


def render_r_case(rep: Report, dev: torch.device, name: str, gs, cam) -> None:
    from voxeltto.core import Gaussians
    from voxeltto.render import render

    cam = cam.to(dev)
    bg = torch.tensor([0.1, 0.2, 0.3], device=dev)
    outs, grads, wts = {}, {}, None
    for impl in ("torch", "triton"):
        params = [p.detach().to(dev).clone().requires_grad_(True)
                  for p in (gs.means, gs.quats, gs.scales, gs.opacities, gs.sh)]
        out = render(Gaussians(*params), cam, mode="R", background=bg, impl=impl)
        if impl == "triton" and out.impl != "triton":
            raise RuntimeError(f"impl='triton' ran {out.impl!r}")
        if wts is None:
            g = torch.Generator().manual_seed(5)
            wts = [torch.randn(t.shape, generator=g).to(dev)
                   for t in (out.rgb, out.alpha, out.depth_expected)]
        loss = (out.rgb * wts[0]).sum() + (out.alpha * wts[1]).sum() + (out.depth_expected * wts[2]).sum()
        grads[impl] = torch.autograd.grad(loss, params)
        outs[impl] = out
    sync(dev)
    a, b = outs["torch"], outs["triton"]
    parts, ok = [], bool(a.alpha.max() > 0.5)
    if not ok:
        parts.append(f"degenerate scene (max alpha {float(a.alpha.max()):.2f})")
    for k in ("rgb", "alpha", "depth_expected", "depth"):
        good, d = _close(getattr(a, k), getattr(b, k), R_ATOL, R_RTOL)
        ok &= good
        parts.append(f"{k} {fmt(d)}" + ("" if good else " (!)"))
    same_n = bool(torch.equal(a.n_contrib, b.n_contrib))
    ok &= same_n
    parts.append("n_contrib equal" if same_n else
                 f"n_contrib differs at {int((a.n_contrib != b.n_contrib).sum())} px (!)")
    n, (H, W) = len(gs.means), a.alpha.shape[-2:]
    size = f"{n} G, {len(cam)}x{H}x{W}"
    rep.add("render", f"R fwd triton vs torch, {name} ({size})",
            f"max|d|: {', '.join(parts)} (tol atol {R_ATOL:g} + rtol {R_RTOL:g})", verdict(ok))
    good, text = _grad_check(grads["torch"], grads["triton"], R_GRAD, NAMES)
    rep.add("render", f"R grads triton vs torch, {name}", f"{text} (tol {R_GRAD:g})", verdict(good))


def render_termination(rep: Report, dev: torch.device) -> None:
    """The test's stack of nearly opaque Gaussians on one ray: the 1e-4 rule cuts both lists alike."""
    from voxeltto.core import Gaussians
    from voxeltto.core.parity import parity_camera as camera
    from voxeltto.render import render

    k = 6
    means = torch.tensor([[0.0, 0.0, 2.0 + 0.5 * i] for i in range(k)])
    gs = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(k, 1), torch.full((k, 3), 0.4),
                   torch.full((k,), 0.98), torch.randn(k, 1, 3, generator=torch.Generator().manual_seed(0)))
    gs, cam = gs.to(dev), camera(h=16, w=16).to(dev)
    a = render(gs, cam, mode="R", impl="torch")
    b = render(gs, cam, mode="R", impl="triton")
    solid = a.alpha > 0.999
    cut = bool((a.n_contrib[solid] < k).any())
    same_n = bool(torch.equal(a.n_contrib, b.n_contrib))
    good, d = _close(a.rgb, b.rgb, R_ATOL, 1e-5)  # the test's allclose(atol=2e-5), default rtol
    rep.add("render", "R early termination (6 near-opaque G, 16x16)",
            f"termination hit: {cut}; n_contrib equal: {same_n}; rgb max|d| {fmt(d)}",
            verdict(cut and same_n and good))


def render_v_case(rep: Report, dev: torch.device, name: str, gs, cam, min_valid: int) -> None:
    from voxeltto.core import Gaussians
    from voxeltto.render import render

    cam = cam.to(dev)
    H, W = cam.height, cam.width
    wts = torch.randn(len(cam), H, W, generator=torch.Generator().manual_seed(2)).to(dev)
    res = {}
    for impl in ("torch", "triton"):
        params = [p.detach().to(dev).clone().requires_grad_(True)
                  for p in (gs.means, gs.quats, gs.scales, gs.opacities)]
        out = render(Gaussians(*params, gs.sh.to(dev)), cam, mode="V", impl=impl, near=0.1, median_iters=24)
        loss = (out.median_t * wts).sum()
        res[impl] = (out, torch.autograd.grad(loss, params))
    sync(dev)
    (a, ga), (b, gb) = res["torch"], res["triton"]
    n_valid = int(a.valid.sum())
    ok = n_valid >= min_valid
    parts = [f"valid px {n_valid}" + ("" if ok else f" < {min_valid} (degenerate scene)")]
    same_valid = bool(torch.equal(a.valid, b.valid))
    ok &= same_valid
    parts.append("valid equal" if same_valid else
                 f"valid differs at {int((a.valid != b.valid).sum())} px (!)")
    good, d = _close(a.median_t, b.median_t, V_ATOL, V_RTOL)
    ok &= good
    parts.append(f"median_t max|d| {fmt(d)}" + ("" if good else " (!)"))
    same_rgb = bool(torch.allclose(a.rgb, b.rgb))  # V colour: the reference on both sides
    ok &= same_rgb
    parts.append("rgb equal" if same_rgb else "rgb differs (!)")
    rep.add("render", f"V median fwd triton vs torch, {name} ({len(gs.means)} G, {len(cam)}x{H}x{W})",
            f"{'; '.join(parts)} (tol atol {V_ATOL:g} + rtol {V_RTOL:g})", verdict(ok))
    good, text = _grad_check(ga, gb, V_GRAD, NAMES[:4])
    rep.add("render", f"V median grads triton vs torch, {name}", f"{text} (tol {V_GRAD:g})", verdict(good))


def check_render(rep: Report, dev: torch.device, dry: bool) -> None:
    try:
        from voxeltto.core import Gaussians
        from voxeltto.core.parity import parity_camera as camera
        from voxeltto.core.parity import parity_scene as random_scene
        from voxeltto.render import triton_available
        from voxeltto.render import triton_r as tr
    except Exception as e:
        rep.add("render", "imports (the renderer test scenes need the dev extras)",
                f"{type(e).__name__}: {e}", "ERROR")
        return
    if not triton_available():
        rep.add("render", "Triton kernels", "triton not importable (pip install triton)", "FAIL")
        return
    if dev.type == "cpu" and not tr.INTERPRET:
        rep.add("render", "Triton kernels", "TRITON_INTERPRET was not 1 when triton was imported", "FAIL")
        return
    # the interpreter tests' scenes, then (GPU only) one larger scene per mode with several tiles
    for seed in (0, 1) if not dry else (0,):
        guarded(rep, "render", f"R scene seed {seed}")(render_r_case)(
            rep, dev, f"test scene seed {seed}", random_scene(30, seed=seed, spread=1.0), camera(h=20, w=35))
    guarded(rep, "render", "R early termination")(render_termination)(rep, dev)
    g = random_scene(10, seed=3, spread=0.5)
    g = Gaussians(g.means, g.quats, g.scales * 2.0, g.opacities.clamp_min(0.5), g.sh)
    guarded(rep, "render", "V test scene")(render_v_case)(rep, dev, "test scene", g, camera(h=20, w=22), 20)
    if dry:
        rep.add("render", "larger scenes (R 3000 G 2x96x128, V 300 G 2x64x64)", "GPU run only", "SKIP")
        return
    g = random_scene(3000, seed=11, spread=1.0, zmin=2.0, zmax=8.0)
    g = Gaussians(g.means, g.quats, g.scales * 0.5, g.opacities, g.sh)
    guarded(rep, "render", "R larger scene")(render_r_case)(rep, dev, "larger scene", g,
                                                              _medium_camera(2, 96, 128, seed=1))
    g = random_scene(300, seed=13, spread=0.5, zmin=2.0, zmax=6.0)
    g = Gaussians(g.means, g.quats, g.scales, g.opacities.clamp_min(0.5), g.sh)
    guarded(rep, "render", "V larger scene")(render_v_case)(rep, dev, "larger scene", g,
                                                              _medium_camera(2, 64, 64, seed=2), 200)


# --------------------------------------------------------------------------------------------------
# 3. sparse conv: spconv vs the torch backend
# --------------------------------------------------------------------------------------------------

SP_FWD, SP_BWD = parity.SPARSE_FWD.atol, parity.SPARSE_BWD.atol  # atol = rtol, as the tests
UNET_TOL = parity.UNET_REL  # max|d| / max|ref| per output / gradient group, fwd and bwd


def _sp_backward(loss, dev: torch.device) -> None:
    from voxeltto.head.sparse import spconv_backend

    if dev.type == "cpu":
        with spconv_backend.single_thread():  # spconv's CPU kernels race with more threads
            loss.backward()
    else:
        loss.backward()


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    s = float(a.abs().max())
    return float((a - b).abs().max()) / s if s > 0 else float((a - b).abs().max())


def sparse_layers(rep: Report, dev: torch.device, seed: int, impl: str, n: int, extent: int,
                  elementwise: bool = True) -> None:
    """The layer stack of tests/test_sparse.py (SubM -> Down -> SubM -> Up), both backends.

    elementwise: the test's assert_close tolerances (its sizes); else (larger sets, whose weight
    gradients sum tens of thousands of terms in another order) max|d| / max|ref| <= UNET_TOL.
    """
    from voxeltto.core.parity import sparse_coords as _coords
    from voxeltto.head.sparse import DownConv3d, SparseTensor, SubMConv3d, UpConv3d
    from voxeltto.head.sparse import torch_backend as tb

    torch.manual_seed(seed)
    c = _coords(n=n, extent=extent, seed=seed, batch=2).to(dev)
    f0 = torch.randn(len(c), 4).to(dev)
    mods = [m.to(dev) for m in (SubMConv3d(4, 8), DownConv3d(8, 16), SubMConv3d(16, 16), UpConv3d(16, 8))]
    sub, down, sub2, up = mods
    outs = {}
    with tb.use_subm_impl(impl):
        for backend in ("torch", "spconv"):
            for m in mods:
                m.zero_grad()
            f = f0.clone().requires_grad_()
            x = SparseTensor.from_coords(f, c, backend=backend, levels=4)
            y = sub(x)
            z = sub2(down(y))
            u = up(z, y)
            if not torch.equal(u.coords, c):
                raise RuntimeError(f"{backend}: the up conv did not restore the input voxels")
            zc = z.coords
            order = torch.argsort(zc[:, 0] * 10**6 + zc[:, 1] * 10**4 + zc[:, 2] * 100 + zc[:, 3])
            ramp = torch.linspace(-1, 1, u.feats.numel(), device=dev).view_as(u.feats)
            loss = (u.feats * ramp).sum() + z.feats.pow(2).sum()
            _sp_backward(loss, dev)
            grads = [f.grad.clone()] + [p.grad.clone() for m in mods for p in (m.weight, m.bias)]
            outs[backend] = dict(y=y.feats.detach(), z=z.feats[order].detach(), zc=zc[order],
                                 u=u.feats.detach(), g=grads)
    sync(dev)
    a, b = outs["torch"], outs["spconv"]
    ok = bool(torch.equal(a["zc"], b["zc"]))
    fwd = [(k, *_close(b[k], a[k], SP_FWD, SP_FWD), _rel(a[k], b[k])) for k in ("y", "z", "u")]
    bwd = [_close(gb, ga, SP_BWD, SP_BWD) for ga, gb in zip(a["g"], b["g"])]
    rel_f = max(r for *_, r in fwd)
    rel_b = max(_rel(ga, gb) for ga, gb in zip(a["g"], b["g"]))
    if elementwise:
        ok_f = ok and all(g for _, g, _, _ in fwd)
        ok_b = all(g for g, _ in bwd)
        tol_f, tol_b = f"tol {SP_FWD:g} abs + rel", f"tol {SP_BWD:g} abs + rel"
    else:
        ok_f, ok_b = ok and rel_f <= UNET_TOL, rel_b <= UNET_TOL
        tol_f = tol_b = f"tol max rel err {UNET_TOL:g}"
    label = f"seed {seed}, subm {impl}, {len(c)} voxels"
    rep.add("sparse", f"layers fwd spconv vs torch ({label})",
            f"coarse coords equal: {ok}; max rel err {fmt(rel_f)}; max|d| "
            + ", ".join(f"{k} {fmt(d)}" for k, _, d, _ in fwd) + f" ({tol_f})",
            verdict(ok_f))
    rep.add("sparse", f"layers bwd spconv vs torch ({label})",
            f"max rel err {fmt(rel_b)} over d feats and 8 weight/bias grads; max|d| "
            f"{fmt(max(d for _, d in bwd))} ({tol_b})", verdict(ok_b))


def sparse_unet(rep: Report, dev: torch.device, n: int, extent: int) -> None:
    """A 3-level SparseUNet (the head's), every weight random (no identity blocks), both backends."""
    from voxeltto.core.parity import sparse_coords as _coords
    from voxeltto.head.config import UNetConfig
    from voxeltto.head.sparse import SparseTensor
    from voxeltto.head.unet import SparseUNet

    torch.manual_seed(21)
    c = _coords(n=n, extent=extent, seed=21, batch=1).to(dev)
    net = SparseUNet(8, UNetConfig(channels=[16, 32, 64], blocks=1)).to(dev)
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.endswith("conv2.weight"):  # zero-initialised: would hide conv1 and its gradients
                p.normal_(0.0, 0.3 / math.sqrt(p[0].numel()))
            elif p.dim() == 1:
                p.add_(0.1 * torch.randn_like(p))
    f0 = torch.randn(len(c), 8).to(dev)
    outs = {}
    for backend in ("torch", "spconv"):
        net.zero_grad()
        f = f0.clone().requires_grad_()
        y = net(SparseTensor.from_coords(f, c, backend=backend, levels=4))
        ramp = torch.linspace(-1, 1, y.feats.numel(), device=dev).view_as(y.feats)
        _sp_backward((y.feats * ramp).sum(), dev)
        outs[backend] = (y.feats.detach(), [f.grad.clone()] + [p.grad.clone() for p in net.parameters()])
    sync(dev)
    (ya, ga), (yb, gb) = outs["torch"], outs["spconv"]
    rel_f = _rel(ya, yb)
    rels = [_rel(x, y) for x, y in zip(ga, gb)]
    label = f"channels 16/32/64, {len(c)} voxels"
    rep.add("sparse", f"U-Net fwd spconv vs torch ({label})",
            f"max|d|/max|ref| {fmt(rel_f)} (tol {UNET_TOL:g})", verdict(rel_f <= UNET_TOL))
    rep.add("sparse", f"U-Net bwd spconv vs torch ({label})",
            f"worst max|d|/max|ref| over d feats and {len(rels) - 1} param grads {fmt(max(rels))} "
            f"(tol {UNET_TOL:g})", verdict(max(rels) <= UNET_TOL))


def check_sparse(rep: Report, dev: torch.device, dry: bool) -> None:
    usable, why = spconv_status(dev)
    if not usable:
        rep.add("sparse", "spconv vs torch backend", f"spconv {why}", "SKIP")
        return
    try:
        from voxeltto.head.sparse import torch_backend as tb
    except Exception as e:
        rep.add("sparse", "imports", f"{type(e).__name__}: {e}", "ERROR")
        return
    if dry:
        guarded(rep, "sparse", "layers")(sparse_layers)(rep, dev, 4, "rulebook", 400, 10)
        guarded(rep, "sparse", "U-Net")(sparse_unet)(rep, dev, 300, 10)
        return
    for impl in tb.SUBM_IMPLS:
        for seed in (4, 5, 6):
            guarded(rep, "sparse", f"layers seed {seed} {impl}")(sparse_layers)(rep, dev, seed, impl, 400, 10)
    guarded(rep, "sparse", "layers large")(sparse_layers)(rep, dev, 7, "rulebook", 60000, 48, False)
    guarded(rep, "sparse", "U-Net")(sparse_unet)(rep, dev, 30000, 40)


# --------------------------------------------------------------------------------------------------
# 4. VFM: bf16 autocast vs float32
# --------------------------------------------------------------------------------------------------

# bf16 keeps 8 significant bits (eps 3.9e-3). With random weights the depth and confidence heads
# are nearly constant (da3-small: depth 0.92-0.99), so their relative differences say little and
# the backbone's own outputs carry the check. Calibrated with CPU bf16 autocast (da3-small, 2 views
# 168x224): backbone features 4-5e-3 relative (Frobenius), depth 2e-5 / 9e-5 relative (median /
# p99), 1.3e-3 of the depth range (p99), pose encoding 4e-3 of its largest entry. Thresholds, with
# several-fold headroom for the CUDA kernels' other summation orders, far below what a wrong cast
# (fp16 overflow, a bf16 head, NaN) gives:
VFM_FEAT = 3e-2  # ||bf16 - fp32|| / ||fp32|| of every out layer's patch and camera tokens
VFM_MED, VFM_P99 = 1e-2, 5e-2  # depth and confidence: median and p99 of |d| / |fp32|
VFM_RANGE = 2e-2  # depth and confidence: p99 of |d| / (max - min of fp32)
VFM_POSE = 3e-2  # pose encoding: max |d| / max |fp32|; rotation / focal are reported, not gated


def _quantile(x: torch.Tensor, q: float) -> float:
    x = x.flatten().float()
    if x.numel() > 1_000_000:  # torch.quantile's size limit
        x = x[torch.randperm(x.numel(), generator=torch.Generator().manual_seed(0))[:1_000_000].to(x.device)]
    return float(torch.quantile(x, q))


def _map_diff(a: torch.Tensor, r: torch.Tensor) -> tuple[float, float, float, bool]:
    """(median, p99 of |a - r| / |r|, p99 of |a - r| / range(r), within the thresholds)."""
    d = (a.float() - r.float()).abs()
    rel = d / r.abs().clamp_min(1e-6)
    spread = float(r.max() - r.min())
    med, p99 = _quantile(rel, 0.5), _quantile(rel, 0.99)
    by_range = _quantile(d, 0.99) / spread if spread > 0 else (0.0 if float(d.max()) == 0 else math.inf)
    ok = bool(torch.isfinite(a).all()) and med <= VFM_MED and p99 <= VFM_P99 and by_range <= VFM_RANGE
    return med, p99, by_range, ok


def check_vfm(rep: Report, dev: torch.device, dry: bool) -> None:
    from voxeltto.model import VoxelTTOConfig
    from voxeltto.vfm import DA3Config, DA3Net

    if dry:
        cfg, name, (n, H, W) = VoxelTTOConfig.preset("tiny").vfm, "tiny preset's VFM", (2, 28, 42)
    else:
        cfg, name, (n, H, W) = DA3Config.preset("da3-small"), "da3-small", (2, 280, 378)
    torch.manual_seed(0)
    net = DA3Net(cfg).eval().to(dev)
    x = torch.randn(1, n, 3, H, W, generator=torch.Generator().manual_seed(1)).to(dev)
    outs = {}
    for bf16 in (True, False):
        net.autocast_cuda = bf16
        with torch.no_grad():
            outs[bf16] = net(x, ref_view_strategy="first")
        sync(dev)
    net.autocast_cuda = True
    a, r = outs[True], outs[False]  # a: autocast (bf16 on CUDA), r: float32
    ac = net._autocast(dev)  # what the forward used with autocast_cuda on
    on = bool(ac._enabled) and ac.fast_dtype == torch.bfloat16
    mode = "bf16 autocast vs fp32" if on else "fp32 vs fp32 (autocast is CUDA only)"
    label = f"{name}, random weights, {n}x{H}x{W}"
    feat = max(float((pa.float() - pr).norm() / pr.norm()) for fa, fr in zip(a.feats, r.feats)
               for pa, pr in zip(fa, fr))
    rep.add("vfm", f"backbone features, {mode} ({label})",
            f"worst relative error over 4 out layers' patch / camera tokens {fmt(feat)} (tol {VFM_FEAT:g})",
            verdict(math.isfinite(feat) and feat <= VFM_FEAT))
    for key, ta, tr in (("depth", a.depth, r.depth), ("confidence", a.depth_conf, r.depth_conf)):
        med, p99, by_range, ok = _map_diff(ta, tr)
        rep.add("vfm", f"{key}, {mode}",
                f"|d|/|fp32| median {fmt(med)}, p99 {fmt(p99)}; p99 |d| / fp32 range {fmt(by_range)} "
                f"(tol {VFM_MED:g}, {VFM_P99:g}, {VFM_RANGE:g})", verdict(ok))
    pose = float((a.pose_enc - r.pose_enc).abs().max() / r.pose_enc.abs().max().clamp_min(1e-12))
    Ra, Rr = a.extrinsics[..., :3, :3].double(), r.extrinsics[..., :3, :3].double()
    cos = ((Ra.transpose(-1, -2) @ Rr).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    rot = float(torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).max())
    fa, fr = a.intrinsics[..., [0, 1], [0, 1]].double(), r.intrinsics[..., [0, 1], [0, 1]].double()
    focal = float(((fa - fr).abs() / fr.abs().clamp_min(1e-6)).max())
    finite = all(bool(torch.isfinite(t).all()) for t in (a.pose_enc, a.extrinsics, a.intrinsics))
    rep.add("vfm", f"cameras, {mode}",
            f"pose encoding max|d|/max|fp32| {fmt(pose)} (tol {VFM_POSE:g}); finite: {finite}; "
            f"info: rotation max {rot:.3f} deg, focal rel {fmt(focal)}",
            verdict(finite and pose <= VFM_POSE))


# --------------------------------------------------------------------------------------------------
# 5. timings: the bench scripts as subprocesses
# --------------------------------------------------------------------------------------------------

def bench_plan(dry: bool, spconv_ok: bool) -> list[tuple[str, list[str], int]]:
    """(name, arguments after the script path, timeout s) in the order they run."""
    if dry:  # tiny sizes on the CPU, one thread: exercises the capture, measures nothing
        return [("render", ["bench/render.py", "--device", "cpu", "--ratio", "300,32", "--repeat", "1"], 90),
                ("head", ["bench/head.py", "--device", "cpu", "--presets", "tiny", "--views", "2",
                          "--size", "56", "--repeat", "1", "--warmup", "0", "--threads", "1"], 90),
                ("vfm", ["bench/vfm.py", "--device", "cpu", "--variants", "da3-small", "--views", "1",
                         "--res", "28x28", "--repeat", "1", "--threads", "1"], 90),
                ("tto", ["bench/tto.py", "--device", "cpu", "--variants", "da3-small", "--views", "2",
                         "--res", "28x28", "--repeat", "1", "--threads", "1"], 90)]
    head = ["bench/head.py", "--device", "cuda", "--presets", "da3-small", "--views", "2", "--size", "518",
            "--repeat", "3", "--warmup", "1"] + (["--compare-backends"] if spconv_ok else [])
    return [("render", ["bench/render.py", "--device", "cuda", "--quick"], 210),
            ("head", head, 120),
            ("vfm", ["bench/vfm.py", "--device", "cuda", "--variants", "da3-small,da3-base", "--views", "2,4",
                     "--res", "280x378", "--repeat", "3"], 90),
            ("tto", ["bench/tto.py", "--device", "cuda", "--variants", "da3-small,da3-base", "--views", "4",
                     "--res", "168x224", "--repeat", "3"], 90)]


def _table_rows(text: str) -> list[str]:
    """Markdown data rows of the script's tables as 'column: value, ...' strings."""
    rows, header = [], None
    for line in text.splitlines():
        line = line.strip()
        if not line.startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if header is None:
            header = cells
        elif not all(set(c) <= set("-: ") for c in cells):
            rows.append(", ".join(f"{h}: {v}" for h, v in zip(header, cells)))
    return rows


def run_bench(rep: Report, name: str, args: list[str], timeout: int, deadline: float) -> None:
    left = deadline - time.perf_counter()
    if left < 20:
        rep.add("timing", f"bench/{name}.py", "not run: the time budget is spent", "SKIP")
        return
    timeout = int(min(timeout, left))
    cmd = [sys.executable, *args]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("TRITON_INTERPRET", None)
    if DRY:
        env["CUDA_VISIBLE_DEVICES"] = ""
    t0 = time.perf_counter()
    # its own process group: on a timeout the bench's own subprocesses (bench/render.py runs one
    # per row) are killed with it instead of running on, holding the GPU
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                         start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
        rc, status = p.returncode, "OK" if p.returncode == 0 else "ERROR"
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        rc, status = None, "TIMEOUT"
    wall = time.perf_counter() - t0
    shown = " ".join(args)
    detail = f"{wall:.0f} s wall" + (f", exit {rc}" if rc else "") + ("" if status != "TIMEOUT" else
                                                                         f", killed after {timeout} s")
    if status == "ERROR":
        last = (err.strip().splitlines() or ["?"])[-1]
        detail += f": {last[:200]}"
    rep.add("timing", f"`{shown}`", detail, status)
    for r in _table_rows(out):
        rep.add("timing", f"bench/{name}.py row", r, "INFO")
    lines = out.strip().splitlines()
    tail = "\n".join(lines[-40:]) if lines else "(no output)"
    if status != "OK":
        tail += "\n--- stderr (tail) ---\n" + "\n".join(err.strip().splitlines()[-15:])
    rep.raw.append((f"`{shown}` ({status}, {wall:.0f} s), last lines of its output", tail))


def check_timings(rep: Report, dry: bool, deadline: float, dev: torch.device) -> None:
    for name, args, timeout in bench_plan(dry, spconv_status(dev)[0]):
        run_bench(rep, name, args, timeout, deadline)


# --------------------------------------------------------------------------------------------------

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="gpu_check.md", help="Markdown report (default gpu_check.md)")
    ap.add_argument("--dry-run-cpu", action="store_true",
                    help="run every check's code on the CPU at tiny sizes (tests this script, not a GPU)")
    ap.add_argument("--budget-s", type=float, default=450.0,
                    help="overall wall-time budget; benches that would start after it are skipped")
    ap.add_argument("--skip-bench", action="store_true", help="parity checks only")
    args = ap.parse_args()
    if args.dry_run_cpu:
        dev = torch.device("cpu")
        torch.set_num_threads(1)
    else:
        if not torch.cuda.is_available():
            print("gpu_check: no CUDA device (torch.cuda.is_available() is False; torch "
                  f"{torch.__version__}). Use --dry-run-cpu to test the script on the CPU.", file=sys.stderr)
            return 2
        dev = torch.device("cuda")
        torch.backends.cuda.matmul.allow_tf32 = False  # true float32 references
        torch.backends.cudnn.allow_tf32 = False
    rep = Report()
    deadline = rep.t0 + args.budget_s
    guarded(rep, "device", "device")(check_device)(rep, dev)
    for section, fn in (("render", check_render), ("sparse", check_sparse), ("vfm", check_vfm)):
        t = time.perf_counter()
        guarded(rep, section, "setup")(fn)(rep, dev, args.dry_run_cpu)
        rep.add(section, "section wall time", f"{time.perf_counter() - t:.1f} s", "INFO")
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    if args.skip_bench:
        rep.add("timing", "benches", "--skip-bench", "SKIP")
    else:
        check_timings(rep, args.dry_run_cpu, deadline, dev)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    where = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU dry run (no GPU)"
    text = rep.markdown(f"VoxelTTO GPU check: {where}, {stamp}")
    print("\n" + text, end="")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    if os.environ.get("OUT"):
        dest = Path(os.environ["OUT"])
        dest.mkdir(parents=True, exist_ok=True)
        if (dest / out.name).resolve() != out.resolve():
            shutil.copyfile(out, dest / out.name)
    return 0 if rep.passed() else 1


if __name__ == "__main__":
    sys.exit(main())
