"""Cameras: validation, rays/projection, resize/crop, converters at the edges."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from voxeltto.core import Cameras, intrinsics_matrix, make_w2c, quat_to_rotmat
from voxeltto.core.geometry import backproject_depth, rotmat_to_quat


def random_cameras(n=3, seed=0, h=30, w=40, centred=False, dtype=torch.float64) -> Cameras:
    g = torch.Generator().manual_seed(seed)
    R = quat_to_rotmat(torch.randn(n, 4, generator=g, dtype=dtype))
    t = torch.randn(n, 3, generator=g, dtype=dtype)
    f = 30 + 20 * torch.rand(n, 2, generator=g, dtype=dtype)
    if centred:
        c = torch.tensor([w / 2, h / 2], dtype=dtype).expand(n, 2)
    else:
        c = torch.tensor([w / 2, h / 2], dtype=dtype) + 3 * torch.randn(n, 2, generator=g, dtype=dtype)
    K = intrinsics_matrix(f[:, 0], f[:, 1], c[:, 0], c[:, 1])
    return Cameras(make_w2c(R, t), K, h, w)


seeds = st.integers(0, 100_000)


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_c2w_w2c_round_trip(seed):
    cams = random_cameras(seed=seed)
    back = Cameras.from_c2w(cams.c2w, cams.K, cams.height, cams.width)
    assert torch.allclose(back.w2c, cams.w2c, atol=1e-12)
    # centres are where the camera-space origin maps
    assert torch.allclose(cams.world_to_camera(cams.centers[:, None].expand(-1, 1, -1).reshape(-1, 3))
                          .diagonal(dim1=0, dim2=1).T, torch.zeros(len(cams), 3, dtype=torch.float64),
                          atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_opengl_round_trip_and_axes(seed):
    cams = random_cameras(seed=seed)
    gl = cams.to_opengl_c2w()
    back = Cameras.from_opengl_c2w(gl, cams.K, cams.height, cams.width)
    assert torch.allclose(back.w2c, cams.w2c, atol=1e-12)
    # OpenGL camera looks down -z and has y up: its -z axis is OpenCV's +z, its y is OpenCV's -y
    assert torch.allclose(-gl[:, :3, 2], cams.c2w[:, :3, 2], atol=1e-12)
    assert torch.allclose(-gl[:, :3, 1], cams.c2w[:, :3, 1], atol=1e-12)
    # 3x4 input works too
    back34 = Cameras.from_opengl_c2w(gl[:, :3], cams.K, cams.height, cams.width)
    assert torch.allclose(back34.w2c, cams.w2c, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_colmap_round_trip(seed):
    cams = random_cameras(seed=seed)
    q, t = cams.to_colmap()
    assert bool((q[:, 0] >= 0).all())
    back = Cameras.from_colmap(q, t, cams.K, cams.height, cams.width)
    assert torch.allclose(back.w2c, cams.w2c, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_da3_pose_encoding_round_trip(seed):
    cams = random_cameras(seed=seed, centred=True)
    enc = cams.to_da3_pose_encoding()
    assert enc.shape == (len(cams), 9)
    # [t_c2w, quat xyzw, fov_h, fov_w]
    assert torch.allclose(enc[:, :3], cams.c2w[:, :3, 3], atol=1e-12)
    assert torch.allclose(enc[:, 7], 2 * torch.atan(cams.height / 2 / cams.fy), atol=1e-12)
    back = Cameras.from_da3_pose_encoding(enc, cams.height, cams.width)
    assert torch.allclose(back.w2c, cams.w2c, atol=1e-10)
    assert torch.allclose(back.K, cams.K, atol=1e-9)


def test_da3_pose_encoding_hand_case():
    # identity rotation, c2w translation (1, 2, 3), 90 degree horizontal fov on a 100x200 image
    enc = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, math.pi / 2, math.pi / 2]], dtype=torch.float64)
    cams = Cameras.from_da3_pose_encoding(enc, 100, 200)
    assert torch.allclose(cams.centers, torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64))
    assert float(cams.fx) == pytest.approx(100.0) and float(cams.fy) == pytest.approx(50.0)
    assert float(cams.cx) == 100.0 and float(cams.cy) == 50.0
    # non-unit quaternion is tolerated (DA3 normalises)
    enc2 = enc.clone()
    enc2[:, 3:7] *= 3.0
    assert torch.allclose(Cameras.from_da3_pose_encoding(enc2, 100, 200).w2c, cams.w2c)


@settings(max_examples=40, deadline=None)
@given(seeds, st.integers(10, 80), st.integers(10, 80))
def test_resize_then_project(seed, h2, w2):
    cams = random_cameras(seed=seed)
    g = torch.Generator().manual_seed(seed)
    X = cams.centers[0] + torch.randn(20, 3, generator=g, dtype=torch.float64) + 4 * cams.c2w[0, :3, 2]
    uv, z = cams.project(X)
    small = cams.resize(h2, w2)
    uv2, z2 = small.project(X)
    scale = torch.tensor([w2 / cams.width, h2 / cams.height], dtype=torch.float64)
    assert torch.allclose(uv2, uv * scale, atol=1e-9)
    assert torch.allclose(z2, z)


def test_crop_then_project():
    cams = random_cameras()
    X = torch.randn(10, 3, dtype=torch.float64) + 5 * cams.c2w[0, :3, 2] + cams.centers[0]
    uv, _ = cams.project(X)
    cr = cams.crop(4, 7, 20, 25)
    uv2, _ = cr.project(X)
    assert torch.allclose(uv2, uv - torch.tensor([7.0, 4.0], dtype=torch.float64), atol=1e-12)
    assert (cr.height, cr.width) == (20, 25)
    with pytest.raises(ValueError, match="outside"):
        cams.crop(20, 0, 20, 10)


def test_backprojected_depth_projects_to_its_pixel():
    cams = random_cameras(n=2, seed=3)
    g = torch.Generator().manual_seed(0)
    depth = 1 + 4 * torch.rand(2, cams.height, cams.width, generator=g, dtype=torch.float64)
    pts = backproject_depth(depth, cams.K, cams.w2c)
    for i in range(2):
        uv, z = cams[i].project(pts[i].reshape(-1, 3))
        assert torch.allclose(uv[0].reshape(cams.height, cams.width, 2), cams.pixel_grid(), atol=1e-9)
        assert torch.allclose(z[0].reshape(cams.height, cams.width), depth[i], atol=1e-10)
    # ray distance: points lie at that distance from the centre
    pts_t = backproject_depth(depth, cams.K, cams.w2c, kind="ray")
    dist = (pts_t - cams.centers[:, None, None]).norm(dim=-1)
    assert torch.allclose(dist, depth, atol=1e-10)


def test_rays_hit_backprojected_points():
    cams = random_cameras(n=2, seed=4)
    o, d = cams.rays()
    assert o.shape == (2, cams.height, cams.width, 3)
    assert torch.allclose(d.norm(dim=-1), torch.ones(2, cams.height, cams.width, dtype=torch.float64))
    depth_t = torch.full((2, cams.height, cams.width), 2.0, dtype=torch.float64)
    pts = backproject_depth(depth_t, cams.K, cams.w2c, kind="ray")
    assert torch.allclose(o + 2.0 * d, pts, atol=1e-10)


def test_indexing_and_cat():
    cams = random_cameras(n=4)
    sub = cams[[0, 2]]
    assert len(sub) == 2 and torch.equal(sub.w2c[1], cams.w2c[2])
    assert len(cams[1]) == 1
    both = Cameras.cat([cams[0], cams[3]])
    assert torch.equal(both.K[1], cams.K[3])


def test_bad_cameras_raise_clear_errors():
    w2c = torch.eye(4).expand(2, 4, 4).clone()
    K = intrinsics_matrix(torch.tensor([10.0, 10.0]), torch.tensor([10.0, 10.0]), torch.tensor([5.0, 5.0]),
                          torch.tensor([5.0, 5.0]))
    Cameras(w2c, K, 10, 10)
    with pytest.raises(ValueError, match="shape"):
        Cameras(w2c[:, :3], K, 10, 10)
    with pytest.raises(ValueError, match="views"):
        Cameras(w2c, K[:1], 10, 10)
    bad = w2c.clone()
    bad[0, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="w2c contains 1 non-finite"):
        Cameras(bad, K, 10, 10)
    K0 = K.clone()
    K0[1, 0, 0] = 0.0
    with pytest.raises(ValueError, match="focal"):
        Cameras(w2c, K0, 10, 10)
    with pytest.raises(ValueError, match="image size"):
        Cameras(w2c, K, 0, 10)
    with pytest.raises(ValueError, match="degenerate quaternion"):
        Cameras.from_colmap(torch.zeros(2, 4), torch.zeros(2, 3), K, 10, 10)
    with pytest.raises(ValueError, match="field of view"):
        Cameras.from_da3_pose_encoding(torch.tensor([[0, 0, 0, 0, 0, 0, 1.0, 0.0, 1.0]]), 10, 10)


def test_rotmat_to_quat_consistent_with_colmap_convention():
    # COLMAP stores qvec (w, x, y, z) of R_w2c; check against a known 90 degree yaw
    R = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=torch.float64)  # +90 about y
    q = rotmat_to_quat(R)
    s = math.sqrt(0.5)
    assert torch.allclose(q, torch.tensor([s, 0, s, 0], dtype=torch.float64), atol=1e-12)


def test_look_at_w2c_frame_target_up_and_roll():
    from voxeltto.core import look_at_w2c

    g = torch.Generator().manual_seed(3)
    eye, target = torch.randn(16, 3, generator=g, dtype=torch.float64), torch.randn(16, 3, generator=g,
                                                                                     dtype=torch.float64)
    w2c = look_at_w2c(eye, target)
    R = w2c[:, :3, :3]
    eye3 = torch.eye(3, dtype=torch.float64).expand(16, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), eye3, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(16, dtype=torch.float64), atol=1e-12)  # right hand
    # the eye maps to the origin, the target onto the optical axis at its distance
    x_eye = (R @ eye[..., None])[..., 0] + w2c[:, :3, 3]
    x_tgt = (R @ target[..., None])[..., 0] + w2c[:, :3, 3]
    assert torch.allclose(x_eye, torch.zeros_like(x_eye), atol=1e-12)
    assert torch.allclose(x_tgt[:, :2], torch.zeros(16, 2, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(x_tgt[:, 2], (target - eye).norm(dim=-1), atol=1e-12)
    # image y (camera y in world: row 1 of R) points away from world up (+y), image x is horizontal
    assert bool((R[:, 1, 1] < 0).all()) and torch.allclose(R[:, 0, 1], torch.zeros(16, dtype=torch.float64),
                                                            atol=1e-12)
    # roll turns the camera about its axis: x towards y
    rolled = look_at_w2c(eye[:1], target[:1], roll=math.pi / 2)[0, :3, :3]
    assert torch.allclose(rolled[0], R[0, 1], atol=1e-12) and torch.allclose(rolled[1], -R[0, 0], atol=1e-12)
    # a single camera, and a view straight along up
    assert look_at_w2c(eye[0], target[0]).shape == (4, 4)
    with pytest.raises(ValueError, match="parallel"):
        look_at_w2c(torch.zeros(3), torch.tensor([0.0, 2.0, 0.0]))
