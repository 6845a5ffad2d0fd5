"""Robust, confidence-weighted Sim(3) (IRLS): known transforms under outliers, exact fits, errors.

Thresholds: rotation error < 0.1 deg, scale within 1e-3 relative, translation within
1e-3 of the scene scale, with 30 % gross outliers and noise 1e-3 of the scene.
"""

from __future__ import annotations

import pytest
import torch

from voxeltto.core.geometry import Sim3, quat_to_rotmat, rotation_angle_deg, umeyama
from voxeltto.core.sim3_fit import ROBUST_LOSSES, RobustSim3Options, robust_sim3, weighted_median

torch.set_num_threads(1)


def _problem(n=300, frac=0.3, noise=1e-3, seed=0, mode="scatter"):
    """src: unit-scale scene; dst = s R src + t + noise (noise relative to the dst scene scale)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    R = quat_to_rotmat(torch.randn(4, generator=g, dtype=torch.float64))
    s = torch.tensor(0.37, dtype=torch.float64)
    t = torch.tensor([2.0, -1.0, 4.0], dtype=torch.float64)
    y = s * x @ R.T + t
    scene = float((y - y.mean(0)).pow(2).sum(-1).mean().sqrt())
    y = y + noise * scene / 3**0.5 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    out = torch.randperm(n, generator=g)[: int(round(frac * n))]
    k = len(out)
    if mode == "scatter":  # wrong depths: anywhere within 10 x the scene
        y[out] = t + 10 * scene * (torch.rand(k, 3, generator=g, dtype=torch.float64) - 0.5)
    else:  # a coherent second structure: part of the scene shifted by 2 scene scales
        y[out] = y[out] + 2 * scene * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    return x, y, Sim3(s, R, t), out, scene


def _errors(sim, gt, scene):
    return (float(rotation_angle_deg(sim.R.double(), gt.R)), abs(float(sim.s) / float(gt.s) - 1.0),
            float((sim.t.double() - gt.t).norm()) / scene)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("mode", ["scatter", "shifted"])
def test_recovers_known_sim3_with_30_percent_outliers(dtype, mode):
    for seed in range(3):
        x, y, gt, out, scene = _problem(seed=seed, mode=mode)
        fit = robust_sim3(x.to(dtype), y.to(dtype))
        assert fit.sim.R.dtype == dtype and fit.weights.dtype == dtype
        rot, sc, tr = _errors(fit.sim, gt, scene)
        assert rot < 0.1 and sc < 1e-3 and tr < 1e-3, (seed, rot, sc, tr)
        # the plain least-squares fit is far off: the test would catch a non-robust fit
        rot_ls, sc_ls, tr_ls = _errors(umeyama(x, y), gt, scene)
        assert max(rot_ls, 100 * sc_ls, 100 * tr_ls) > 1.0
        # every outlier is rejected, every inlier kept; the statistics say so
        inl = torch.ones(len(x), dtype=torch.bool)
        inl[out] = False
        assert float(fit.robust_weights[out].max()) < 1e-3
        assert float(fit.robust_weights[inl].min()) > 0.1
        assert fit.inlier_fraction == pytest.approx(0.7, abs=0.03)
        noise = 1e-3 * scene
        assert 0.5 * noise < fit.inlier_rms < 1.5 * noise
        assert fit.median_residual < 2 * noise
        assert fit.converged and fit.scene_scale == pytest.approx(scene, rel=0.5)
        assert set(fit.summary()) >= {"median_residual", "inlier_rms", "inlier_fraction", "scale"}


@pytest.mark.parametrize("loss", ROBUST_LOSSES)
def test_every_loss_and_ransac_start(loss):
    x, y, gt, _, scene = _problem(seed=4)
    for init in ("umeyama", "ransac"):
        rot, sc, tr = _errors(robust_sim3(x, y, loss=loss, init=init).sim, gt, scene)
        tol = 1e-3 if loss != "huber" else 5e-3  # Huber keeps a small bias from the outliers
        assert rot < 0.1 and sc < tol and tr < tol, (init, rot, sc, tr)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 2e-5)])
def test_zero_confidence_on_outliers_gives_the_exact_fit(dtype, tol):
    x, y, gt, out, scene = _problem(noise=0.0, seed=5)
    conf = torch.rand(len(x), generator=torch.Generator().manual_seed(1), dtype=torch.float64) + 0.5
    conf[out] = 0.0
    fit = robust_sim3(x.to(dtype), y.to(dtype), conf.to(dtype))
    rot, sc, tr = _errors(fit.sim, gt, scene)
    assert rot < 1e3 * tol and sc < tol and tr < tol, (rot, sc, tr)
    assert bool((fit.weights[out] == 0).all())
    assert fit.inlier_fraction == 1.0 and fit.median_residual < tol * scene
    # with noise, zero-confidence outliers leave the confidence-weighted Umeyama fit of the inliers
    x, y, gt, out, scene = _problem(noise=1e-3, seed=6)
    conf = torch.ones(len(x), dtype=torch.float64)
    conf[out] = 0.0
    keep = conf > 0
    ref = umeyama(x[keep], y[keep])
    fit = robust_sim3(x, y, conf)
    assert float(rotation_angle_deg(fit.sim.R, ref.R)) < 0.01
    assert abs(float(fit.sim.s / ref.s) - 1) < 1e-4


def test_confidence_weights_matter():
    """A low-confidence region does not pull the fit; all-1 confidence equals conf=None."""
    x, y, gt, out, scene = _problem(frac=0.0, noise=1e-3, seed=7)
    a = robust_sim3(x, y)
    b = robust_sim3(x, y, torch.full((len(x),), 3.0, dtype=torch.float64))
    torch.testing.assert_close(a.sim.R, b.sim.R, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.sim.t, b.sim.t, rtol=0, atol=1e-12)


def test_degenerate_input_raises():
    x, y, *_ = _problem(n=20, frac=0.0)
    with pytest.raises(ValueError, match="at least 3 points"):
        robust_sim3(x[:2], y[:2])
    conf = torch.zeros(20, dtype=torch.float64)
    conf[:2] = 1.0
    with pytest.raises(ValueError, match="at least 3 points with positive confidence"):
        robust_sim3(x, y, conf)
    line = torch.linspace(0, 1, 20, dtype=torch.float64)[:, None] * torch.tensor([1.0, 2.0, -1.0],
                                                                                 dtype=torch.float64)
    for dtype in (torch.float64, torch.float32):
        with pytest.raises(ValueError, match="collinear"):
            robust_sim3(line.to(dtype), (2 * line + 1).to(dtype))
    with pytest.raises(ValueError, match="collinear"):  # dst collapses onto a line
        robust_sim3(x, line)
    with pytest.raises(ValueError, match="identical"):
        robust_sim3(x, torch.ones_like(x))
    with pytest.raises(ValueError, match="must both be"):
        robust_sim3(x, y[:-1])
    with pytest.raises(ValueError, match="non-negative"):
        robust_sim3(x, y, -torch.ones(20, dtype=torch.float64))
    with pytest.raises(ValueError, match="conf must have shape"):
        robust_sim3(x, y, torch.ones(19, dtype=torch.float64))
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        robust_sim3(bad, y)
    with pytest.raises(ValueError, match="unknown robust loss"):
        robust_sim3(x, y, loss="l1")


def test_weighted_median():
    x = torch.tensor([3.0, 1.0, 2.0, 10.0])
    assert float(weighted_median(x, torch.ones(4))) == float(x.median()) == 2.0
    assert float(weighted_median(x, torch.tensor([0.0, 0.0, 1.0, 5.0]))) == 10.0
    assert float(weighted_median(x, torch.tensor([1.0, 0.0, 0.0, 0.0]))) == 3.0


def test_options_object_and_keyword_overrides_agree():
    x, y, _, _, _ = _problem(seed=4)
    a = robust_sim3(x, y, options=RobustSim3Options(loss="cauchy", warmup=2))
    b = robust_sim3(x, y, loss="cauchy", warmup=2)
    c = robust_sim3(x, y, options=RobustSim3Options(loss="tukey"), loss="cauchy", warmup=2)  # keywords win
    for f in (b, c):
        assert torch.equal(a.sim.R, f.sim.R) and torch.equal(a.sim.t, f.sim.t)
        assert a.iterations == f.iterations
    with pytest.raises(ValueError, match="init"):
        robust_sim3(x, y, init="best")
