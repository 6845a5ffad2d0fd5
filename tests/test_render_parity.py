"""Parity of both renderers with the third-party brute-force float64 oracle fixtures.

Every folder holding ``scene.npz`` and ``expected.npz`` under each path of
``VOXELTTO_RENDER_FIXTURES`` (colon-separated; default ``../shared/fixtures/render``) is a case.
Criteria (issue 4), leaving out only the pixels the oracle marks fragile: RGB PSNR >= 40 dB and
alpha within 5e-3 for both modes; R expected depth within 1e-3 relative; V median depth within
1e-3 relative where both mark it valid; valid masks agreeing on >= 99 % of pixels.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from voxeltto.core import Cameras, Gaussians, rgb_to_sh
from voxeltto.metrics import psnr
from voxeltto.render import render

DEFAULT_ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "render"


def fixture_dirs() -> list[Path]:
    env = os.environ.get("VOXELTTO_RENDER_FIXTURES")
    roots = [Path(p) for p in env.split(":") if p] if env else [DEFAULT_ROOT]
    found = []
    for root in roots:
        if not root.is_dir():
            continue
        for sc in sorted(root.rglob("scene.npz")):
            if (sc.parent / "expected.npz").is_file():
                found.append(sc.parent)
    return found


def load_scene(folder: Path, dtype=torch.float32):
    """(Gaussians, Cameras, background, near, far) of a fixture folder."""
    with np.load(folder / "scene.npz") as s:
        s = {k: s[k] for k in s.files}

    def t(k):
        return torch.from_numpy(np.asarray(s[k])).to(dtype)

    sh = t("sh") if "sh" in s else rgb_to_sh(t("colors"))[:, None, :]
    g = Gaussians(t("means"), t("quats"), t("scales"), t("opacities"), sh)
    cam = Cameras(t("viewmat")[None], t("K")[None], int(s["height"]), int(s["width"]))
    return g, cam, t("background"), float(s["near"]), float(s["far"])


def load_expected(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "expected.npz") as e:
        return {k: e[k] for k in e.files}


def pooled_psnr(a: np.ndarray, b: np.ndarray) -> float:
    """:func:`voxeltto.metrics.psnr` of two (P, 3) pixel sets, their MSE pooled over all P."""
    def img(x):
        return torch.from_numpy(np.asarray(x, np.float64)).T[None, :, :, None]

    return float(psnr(img(a), img(b), clip=False)[0])


_DIRS = fixture_dirs()
_CACHE: dict = {}


IMPLS = ["torch", "numba"]  # the reference and the compiled CPU kernels, held to the same criteria


def rendered(folder: Path, mode: str, impl: str):
    key = (str(folder), mode, impl)
    if key not in _CACHE:
        g, cam, bg, near, far = load_scene(folder)
        with torch.no_grad():
            _CACHE[key] = render(g, cam, mode=mode, background=bg, near=near, far=far, impl=impl)
        assert _CACHE[key].impl == impl
    return _CACHE[key]


def test_fixtures_are_found():
    # The shipped set must be visible (a path typo would otherwise pass vacuously).
    where = os.environ.get("VOXELTTO_RENDER_FIXTURES", DEFAULT_ROOT)
    assert len(_DIRS) >= 1, f"no render fixtures under {where}"


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", ["R", "V"])
@pytest.mark.parametrize("folder", _DIRS, ids=[d.name for d in _DIRS])
def test_rgb_alpha_parity(folder, mode, impl):
    e = load_expected(folder)
    out = rendered(folder, mode, impl)
    ok = ~e[f"fragile_{mode}"]
    rgb = out.rgb[0].permute(1, 2, 0).numpy()
    alpha = out.alpha[0].numpy()
    assert rgb.shape == e[f"rgb_{mode}"].shape
    p = pooled_psnr(rgb[ok], e[f"rgb_{mode}"][ok])
    assert p >= 40.0, f"{mode} rgb PSNR {p:.2f} dB"
    err = np.abs(alpha - e[f"alpha_{mode}"])[ok].max()
    assert err <= 5e-3, f"{mode} alpha max error {err:.3e}"
    assert np.isfinite(rgb).all() and np.isfinite(alpha).all()


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("folder", _DIRS, ids=[d.name for d in _DIRS])
def test_r_expected_depth_parity(folder, impl):
    e = load_expected(folder)
    out = rendered(folder, "R", impl)
    ok = ~e["fragile_R"]
    ref = e["depth_R_expected"].astype(np.float64)
    got = out.depth_expected[0].numpy().astype(np.float64)
    rel = np.abs(got - ref) / np.maximum(np.abs(ref), 1e-3)
    assert rel[ok].max() <= 1e-3, f"R expected depth max rel error {rel[ok].max():.3e}"
    # the normalised depth is what ``depth`` holds in R
    solid = ok & (e["alpha_R"] > 0.5)
    if solid.any():
        refn = e["depth_R_expected_norm"].astype(np.float64)
        reln = np.abs(out.depth[0].numpy() - refn) / np.maximum(np.abs(refn), 1e-3)
        assert reln[solid].max() <= 1e-3


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("folder", _DIRS, ids=[d.name for d in _DIRS])
def test_v_median_depth_parity(folder, impl):
    e = load_expected(folder)
    out = rendered(folder, "V", impl)
    fragile = e["fragile_median_V"]
    valid, ref_valid = out.valid[0].numpy(), e["valid_V"]
    agree = (valid == ref_valid)[~fragile].mean()
    assert agree >= 0.99, f"valid masks agree on {agree:.4f} of the pixels"
    both = valid & ref_valid & ~fragile
    for got, key in ((out.median_t, "median_t_V"), (out.median_z, "median_z_V"), (out.depth, "median_z_V")):
        g = got[0].numpy().astype(np.float64)
        ref = e[key].astype(np.float64)
        if both.any():
            rel = np.abs(g - ref)[both] / np.abs(ref)[both]
            assert rel.max() <= 1e-3, f"{key}: max rel error {rel.max():.3e}"
        assert (g[~valid] == 0).all(), "median maps must hold 0 where invalid"
