"""The README's suggested float32 tolerances on the shipped oracle fixtures (tighter than the issue's
acceptance criteria, which tests/test_render_parity.py checks on any fixture set)."""

from __future__ import annotations

import numpy as np
import pytest

from test_render_parity import DEFAULT_ROOT, IMPLS, rendered

_SHIPPED = sorted(p.parent for p in DEFAULT_ROOT.glob("*/scene.npz") if (p.parent / "expected.npz").is_file())


def _expected(folder):
    with np.load(folder / "expected.npz") as e:
        return {k: e[k] for k in e.files}


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("folder", _SHIPPED, ids=[d.name for d in _SHIPPED])
def test_suggested_tolerances(folder, impl):
    e = _expected(folder)
    for mode in ("R", "V"):
        out = rendered(folder, mode, impl)
        ok = ~e[f"fragile_{mode}"]
        rgb = out.rgb[0].permute(1, 2, 0).numpy()
        assert np.abs(rgb - e[f"rgb_{mode}"]).max(-1)[ok].max() <= 1e-4
        assert np.abs(out.alpha[0].numpy() - e[f"alpha_{mode}"])[ok].max() <= 1e-4
        assert (out.n_contrib[0].numpy() == e[f"n_contrib_{mode}"])[ok].mean() >= 0.999
    r = rendered(folder, "R", impl)
    ref = e["depth_R_expected"]
    rel = np.abs(r.depth_expected[0].numpy() - ref) / np.maximum(np.abs(ref), 1e-3)
    assert rel[~e["fragile_R"]].max() <= 1e-4
    v = rendered(folder, "V", impl)
    fragile = e["fragile_median_V"]
    assert ((v.valid[0].numpy() == e["valid_V"]) | fragile).all(), "valid_V may flip only where fragile"
    both = v.valid[0].numpy() & e["valid_V"] & ~fragile
    ref_t = e["median_t_V"].astype(np.float64)
    tol = 1e-4 * ref_t + 1e-5 / np.maximum(np.abs(e["median_dTdt_V"].astype(np.float64)), 1e-30)
    err = np.abs(v.median_t[0].numpy() - ref_t)
    worst = (err[both] / tol[both]).max() if both.any() else 0.0
    assert (err[both] <= tol[both]).all(), f"median error / tolerance up to {worst:.3f}"
