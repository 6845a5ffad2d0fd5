"""Chamfer distances on analytic surfaces and the DTU protocol on a constructed scan."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from voxeltto.metrics import DTUMask, chamfer_distance, depth_to_points, dtu_chamfer, load_dtu_mask
from voxeltto.metrics.chamfer import nearest_distances, radius_downsample


def _sphere(n: int, radius: float, center=(0.0, 0.0, 0.0), seed: int = 0) -> np.ndarray:
    """n points uniform on a sphere (normalised Gaussians)."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True) + np.asarray(center)


def test_concentric_spheres_known_distance():
    # every point of one sphere is exactly d = |R1 - R2| from the other surface. Random sampling of
    # the reference at density rho adds a lateral offset l to the nearest neighbour, about
    # l^2 / (2 d) on top of d, with E[l^2] = 1 / (pi rho) for a Poisson sample: a known bias.
    n, r1, r2 = 30_000, 50.0, 53.0
    inner = _sphere(n, r1, seed=1)
    outer = _sphere(n, r2, seed=2)
    c = chamfer_distance(inner, outer)
    d = r2 - r1
    for k, r_ref in (("accuracy", r2), ("completeness", r1)):
        bias = 1.0 / (2 * math.pi * (n / (4 * math.pi * r_ref**2)) * d)
        assert d + 0.5 * bias < c[k] < d + 1.5 * bias, (k, c[k], bias)
    assert c["overall"] == pytest.approx((c["accuracy"] + c["completeness"]) / 2)
    # with a 20 mm cap, a far outlier cluster does not move the numbers
    outl = np.vstack([inner, _sphere(500, 5.0, center=(500.0, 0, 0), seed=3)])
    capped = chamfer_distance(outl, outer, max_dist=20.0)
    assert capped["accuracy"] == pytest.approx(c["accuracy"], abs=1e-9)
    assert chamfer_distance(outl, outer)["accuracy"] > c["accuracy"] + 1.0


def test_parallel_planes_exact():
    xs = np.arange(0, 20.0, 0.5)
    gx, gy = np.meshgrid(xs, xs)
    a = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    b = a + np.array([0, 0, 1.25])
    c = chamfer_distance(a, torch.from_numpy(b))
    assert c["accuracy"] == pytest.approx(1.25, abs=1e-12) and c["overall"] == pytest.approx(1.25, abs=1e-12)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        chamfer_distance(a[:, :2], b)
    with pytest.raises(ValueError, match="non-finite"):
        chamfer_distance(np.vstack([a, [np.nan, 0, 0]]), b)
    with pytest.raises(ValueError, match="empty"):
        nearest_distances(a, np.zeros((0, 3)))


def test_radius_downsample_spacing_and_cover():
    pts = np.random.default_rng(0).uniform(0, 3, size=(4000, 3))
    kept = radius_downsample(pts, 0.2, seed=0)
    assert 50 < len(kept) < len(pts)
    # no two kept points closer than the radius ...
    d = np.linalg.norm(kept[:, None] - kept[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.2
    # ... and every input point has a kept point within it (greedy covering)
    assert nearest_distances(pts, kept).max() <= 0.2 + 1e-12
    np.testing.assert_array_equal(kept, radius_downsample(pts, 0.2, seed=0))  # seeded = reproducible


def test_radius_downsample_is_the_official_greedy_loop():
    # DTUeval-python: shuffle, then for each point still alive drop all its radius neighbours
    pts = np.random.default_rng(1).uniform(0, 1.5, size=(600, 3))
    p = pts.copy()
    np.random.default_rng(7).shuffle(p, axis=0)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    mask = np.ones(len(p), dtype=bool)
    for curr in range(len(p)):
        if mask[curr]:
            mask[np.flatnonzero(d[curr] <= 0.2)] = False
            mask[curr] = True
    np.testing.assert_array_equal(radius_downsample(pts, 0.2, seed=7), p[mask])


def _constructed_scan():
    """A DTU-like scan in mm: GT object = sphere r=20 at (0, 0, 30) plus a table at z = 0; the
    ground plane z = 5 keeps the object only. ObsMask observes the x < 10 half-space, 1 mm cells."""
    gt_obj = _sphere(40_000, 20.0, center=(0, 0, 30), seed=10)
    xs = np.arange(-20, 20, 0.5)
    gx, gy = np.meshgrid(xs, xs)
    table = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    gt = np.vstack([gt_obj, table])
    bb = np.array([[-25.0, -25.0, -2.0], [25.0, 25.0, 55.0]])
    res = 1.0
    shape = tuple(int(v) for v in np.round((bb[1] - bb[0]) / res) + 1)
    obs = np.zeros(shape, dtype=bool)
    obs[: int(round((10 - bb[0, 0]) / res)) + 1] = True  # cells with x <= 10
    plane = np.array([0.0, 0.0, 1.0, -5.0])
    return gt, DTUMask(obs, bb, res, plane)


def test_dtu_protocol_constructed():
    gt, mask = _constructed_scan()
    # prediction: the object surface 1 mm too large, densely sampled (the 0.2 mm thinning matters),
    # plus 5 mm-off junk in the unobserved half (x > 15) and far points outside the box
    pred_obj = _sphere(50_000, 21.0, center=(0, 0, 30), seed=11)
    junk = _sphere(8000, 25.0, center=(0, 0, 30), seed=12)
    junk = junk[junk[:, 0] > 15]  # a shell 5 mm outside the object, only where x > 15 (unobserved)
    far = _sphere(500, 3.0, center=(0, 0, 400), seed=13)
    pred = np.vstack([pred_obj, junk, far])
    out = dtu_chamfer(pred, gt, mask)
    assert out["n_downsampled"] < out["n_pred"]
    assert out["n_in_box"] == out["n_downsampled"] - int(
        (radius_downsample(pred, 0.2, seed=0)[:, 2] > 55 + 120).sum())
    # accuracy: only observed (x <= 10) points, all exactly 1 mm off the GT sphere; junk and the far
    # cluster are excluded, the table is irrelevant for pred -> gt
    rho_gt = 40_000 / (4 * math.pi * 20.0**2)
    assert 1.0 <= out["accuracy"] < 1.0 + 1.5 / (2 * math.pi * rho_gt * 1.0)  # sampling bias, see above
    # completeness: GT object points above the plane only (the table is below it and would add
    # distances up to 20 mm); all are ~1 mm from the prediction
    assert 1.0 <= out["completeness"] < 1.05
    assert out["n_gt_above_plane"] == int((gt[:, 2] > 5).sum())
    assert out["overall"] == pytest.approx((out["accuracy"] + out["completeness"]) / 2)
    # without the observation mask the junk would raise accuracy: check the mask did something
    everything = DTUMask(np.ones_like(mask.obs_mask), mask.bb, mask.res, mask.plane)
    assert dtu_chamfer(pred, gt, everything)["accuracy"] > out["accuracy"] + 0.1
    # and without the plane the table would raise completeness
    no_plane = DTUMask(mask.obs_mask, mask.bb, mask.res, np.array([0, 0, 0, 1.0]))
    assert dtu_chamfer(pred, gt, no_plane)["completeness"] > out["completeness"] + 1.0


def test_dtu_mask_files(tmp_path):
    from scipy.io import savemat

    _, mask = _constructed_scan()
    (tmp_path / "ObsMask").mkdir()
    savemat(tmp_path / "ObsMask" / "ObsMask24_10.mat", {"ObsMask": mask.obs_mask.astype(np.uint8),
                                                        "BB": mask.bb, "Res": np.array([[mask.res]])})
    savemat(tmp_path / "ObsMask" / "Plane24.mat", {"P": mask.plane.reshape(4, 1)})
    m = load_dtu_mask(tmp_path, 24)
    np.testing.assert_array_equal(m.obs_mask, mask.obs_mask)
    np.testing.assert_array_equal(m.bb, mask.bb)
    assert m.res == 1.0 and m.plane.tolist() == [0, 0, 1, -5]
    with pytest.raises(FileNotFoundError, match="ObsMask25_10.mat"):
        load_dtu_mask(tmp_path, 25)


def test_depth_to_points_on_a_plane():
    # a fronto-parallel wall at z = 2 seen by an identity camera: every point has z = 2 and lies
    # on the pixel-centre rays
    h, w = 6, 8
    K = torch.tensor([[[10.0, 0, 4.0], [0, 10.0, 3.0], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.full((1, h, w), 2.0, dtype=torch.float64)
    depth[0, 0, 0] = 0.0  # dropped
    cols = torch.rand(1, 3, h, w, dtype=torch.float64)
    pts, c = depth_to_points(depth, K, torch.eye(4, dtype=torch.float64)[None], colors=cols)
    assert pts.shape == (h * w - 1, 3) and c.shape == (h * w - 1, 3)
    torch.testing.assert_close(pts[:, 2], torch.full((h * w - 1,), 2.0, dtype=torch.float64))
    # pixel (1, 0) centre (1.5, 0.5) -> x = (1.5 - 4) / 10 * 2
    assert float(pts[0, 0]) == pytest.approx((1.5 - 4.0) / 10 * 2) and math.isclose(float(pts[0, 1]), -0.5)
    torch.testing.assert_close(c[0], cols[0, :, 0, 1])
