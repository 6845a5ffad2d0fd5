"""Quaternions, rotations, Sim(3)/Umeyama and camera-set normalisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from voxeltto.core.geometry import (
    Sim3,
    affine_inverse,
    camera_centers,
    make_w2c,
    normalize_to_first_camera,
    quat_multiply,
    quat_to_rotmat,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    rotation_angle_deg,
    rotmat_to_quat,
    umeyama,
    umeyama_ransac,
)

finite = st.floats(-1.0, 1.0, allow_nan=False)
quat_st = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 1e-2)


def random_rotations(n: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_to_rotmat(torch.randn(n, 4, generator=g, dtype=dtype))


@settings(max_examples=200, deadline=None)
@given(quat_st)
def test_quaternion_round_trip(q):
    q = torch.tensor(q, dtype=torch.float64)
    R = quat_to_rotmat(q)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.det(R) == pytest.approx(1.0, abs=1e-12)
    q2 = rotmat_to_quat(R)
    qn = q / q.norm()
    # q and -q are the same rotation; rotmat_to_quat picks w >= 0
    assert torch.allclose(q2, qn, atol=1e-9) or torch.allclose(q2, -qn, atol=1e-9)
    assert q2[0] >= 0


def test_quaternion_matches_hand_computed_rotation():
    # 90 degrees about z: x axis -> y axis
    q = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)], dtype=torch.float64)
    R = quat_to_rotmat(q)
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)


def test_rotmat_to_quat_180_degrees():
    for axis in torch.eye(3, dtype=torch.float64):
        R = 2 * torch.outer(axis, axis) - torch.eye(3, dtype=torch.float64)  # 180 deg about axis
        assert torch.allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-12)


def test_quat_order_helpers_and_product():
    q = torch.tensor([0.1, 0.2, 0.3, 0.4])
    assert torch.equal(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(q)), q)
    assert torch.equal(quat_wxyz_to_xyzw(q), torch.tensor([0.2, 0.3, 0.4, 0.1]))
    a = torch.randn(5, 4, dtype=torch.float64)
    b = torch.randn(5, 4, dtype=torch.float64)
    assert torch.allclose(quat_to_rotmat(quat_multiply(a, b)), quat_to_rotmat(a) @ quat_to_rotmat(b),
                          atol=1e-12)


def test_degenerate_and_nonfinite_quaternions_raise():
    with pytest.raises(ValueError, match="degenerate quaternion"):
        quat_to_rotmat(torch.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        quat_to_rotmat(torch.tensor([1.0, float("nan"), 0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        quat_to_rotmat(torch.zeros(3))
    # hot-path variant: identity instead of NaN
    assert torch.equal(quat_to_rotmat(torch.zeros(4), validate=False), torch.eye(3))


def test_rotation_angle_small_and_large():
    for ang in [1e-7, 1e-3, 0.5, 3.0, math.pi - 1e-6]:
        q = torch.tensor([math.cos(ang / 2), math.sin(ang / 2) / math.sqrt(3)] + [math.sin(ang / 2) /
                                                                                  math.sqrt(3)] * 2,
                         dtype=torch.float64)
        R = quat_to_rotmat(q)
        got = float(rotation_angle_deg(torch.eye(3, dtype=torch.float64), R))
        assert got == pytest.approx(math.degrees(ang), rel=1e-6, abs=1e-9)


@settings(max_examples=50, deadline=None)
@given(quat_st, st.tuples(finite, finite, finite))
def test_affine_inverse_round_trip(q, t):
    T = make_w2c(quat_to_rotmat(torch.tensor(q, dtype=torch.float64)), torch.tensor(t, dtype=torch.float64))
    assert torch.allclose(affine_inverse(T) @ T, torch.eye(4, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(affine_inverse(affine_inverse(T)), T, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.2, 5.0))
def test_umeyama_recovers_sim3_under_noise(seed, scale):
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(1000, 3, generator=g, dtype=torch.float64)
    R = random_rotations(1, seed)[0]
    t = torch.randn(3, generator=g, dtype=torch.float64)
    dst = scale * src @ R.T + t
    extent = (dst - dst.mean(0)).norm(dim=-1).mean()  # 1 % of the cloud's radius
    dst_noisy = dst + 0.01 * extent * torch.randn(dst.shape, generator=g, dtype=torch.float64)
    sim = umeyama(src, dst_noisy)
    assert float(rotation_angle_deg(sim.R, R)) < 0.1
    assert float(sim.s) == pytest.approx(scale, rel=1e-2)
    # exact data -> exact recovery
    sim_exact = umeyama(src, dst)
    assert torch.allclose(sim_exact.R, R, atol=1e-10)
    assert float(sim_exact.s) == pytest.approx(scale, rel=1e-10)
    assert torch.allclose(sim_exact.t, t, atol=1e-9)


def test_umeyama_se3_and_reflection_guard():
    src = torch.randn(50, 3, dtype=torch.float64)
    R = random_rotations(1, 3)[0]
    dst = src @ R.T + 1.0
    sim = umeyama(src, dst, with_scale=False)
    assert float(sim.s) == 1.0 and torch.allclose(sim.R, R, atol=1e-10)
    mirrored = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    assert torch.det(umeyama(src, mirrored).R) == pytest.approx(1.0)


def test_umeyama_bad_input():
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(torch.zeros(2, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="must match"):
        umeyama(torch.zeros(5, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="identical"):
        umeyama(torch.ones(5, 3), torch.randn(5, 3))
    with pytest.raises(ValueError, match="non-finite"):
        umeyama(torch.full((5, 3), float("inf")), torch.randn(5, 3))


def test_umeyama_ransac_ignores_outliers():
    g = torch.Generator().manual_seed(1)
    src = torch.randn(30, 3, generator=g, dtype=torch.float64)
    R = random_rotations(1, 5)[0]
    dst = 2.0 * src @ R.T + 0.5
    dst[:5] += 20.0 * torch.randn(5, 3, generator=g, dtype=torch.float64)  # gross outliers
    plain = umeyama(src, dst)
    robust = umeyama_ransac(src, dst, iterations=30)
    assert float(rotation_angle_deg(robust.R, R)) < 1e-6
    assert float(robust.s) == pytest.approx(2.0, rel=1e-8)
    assert float(rotation_angle_deg(plain.R, R)) > 1e-3  # the plain fit is pulled off


def test_sim3_apply_w2c_keeps_projections():
    g = torch.Generator().manual_seed(0)
    R = random_rotations(4, 1)
    t = torch.randn(4, 3, generator=g, dtype=torch.float64)
    w2c = make_w2c(R, t)
    sim = Sim3(torch.tensor(2.5, dtype=torch.float64), random_rotations(1, 2)[0],
               torch.randn(3, generator=g, dtype=torch.float64))
    X = torch.randn(10, 3, generator=g, dtype=torch.float64)
    cam = torch.einsum("nij,pj->npi", w2c[:, :3, :3], X) + w2c[:, None, :3, 3]
    w2c2 = sim.apply_w2c(w2c)
    X2 = sim.apply_points(X)
    cam2 = torch.einsum("nij,pj->npi", w2c2[:, :3, :3], X2) + w2c2[:, None, :3, 3]
    assert torch.allclose(cam2, 2.5 * cam, atol=1e-10)  # camera coords scale with s
    assert torch.allclose(sim.inverse().apply_points(X2), X, atol=1e-12)


def test_normalize_to_first_camera():
    R = random_rotations(5, 7)
    t = torch.randn(5, 3, dtype=torch.float64) * 3
    w2c = make_w2c(R, t)
    norm, sim = normalize_to_first_camera(w2c)
    assert torch.allclose(norm[0], torch.eye(4, dtype=torch.float64), atol=1e-12)
    assert float(camera_centers(norm).norm(dim=-1).mean()) == pytest.approx(1.0, rel=1e-12)
    assert torch.allclose(sim.inverse().apply_w2c(norm), w2c, atol=1e-10)
    # invariance: a global Sim(3) of the input does not change the normalised cameras
    g = Sim3(torch.tensor(3.0, dtype=torch.float64), random_rotations(1, 9)[0],
             torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    norm2, _ = normalize_to_first_camera(g.apply_w2c(w2c))
    assert torch.allclose(norm2, norm, atol=1e-10)
