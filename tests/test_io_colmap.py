"""COLMAP models: text and binary both ways, exact camera round trips, undistortion, refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from voxeltto.data import make_scene, make_trajectory, render_views
from voxeltto.data.procedural import render_rays
from voxeltto.io.colmap import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    ColmapPoints,
    cameras_to_model,
    colmap_K,
    distort_normalized,
    model_to_cameras,
    read_model,
    undistort_image,
    undistort_normalized,
    write_model,
)


def _model(seed=0):
    rng = np.random.default_rng(seed)
    cams = {
        1: ColmapCamera(1, "PINHOLE", 64, 48, [50.1, 51.2, 32.3, 24.4]),
        2: ColmapCamera(2, "OPENCV", 64, 48, [50.0, 50.0, 32.0, 24.0, -0.1, 0.01, 1e-3, -2e-3]),
        3: ColmapCamera(3, "SIMPLE_PINHOLE", 64, 48, [40.0, 31.5, 23.5]),
    }
    ims = {}
    for i in range(1, 5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        n2d = int(rng.integers(0, 4))
        ims[i * 3] = ColmapImage(
            i * 3,
            q,
            rng.normal(size=3),
            1 + i % 3,
            f"img_{i:03d}.png",
            rng.uniform(0, 60, size=(n2d, 2)),
            rng.integers(-1, 9, size=n2d),
        )
    P = 5
    pts = ColmapPoints(
        np.arange(1, P + 1),
        rng.normal(size=(P, 3)),
        rng.integers(0, 256, (P, 3)).astype(np.uint8),
        rng.uniform(0, 2, P),
        [rng.integers(0, 9, size=(int(rng.integers(0, 4)), 2)) for _ in range(P)],
    )
    return ColmapModel(cams, ims, pts)


def _assert_same(a: ColmapModel, b: ColmapModel):
    assert a.cameras.keys() == b.cameras.keys() and a.images.keys() == b.images.keys()
    for k, c in a.cameras.items():
        d = b.cameras[k]
        assert (c.model, c.width, c.height) == (d.model, d.width, d.height)
        np.testing.assert_array_equal(c.params, d.params)
    for k, im in a.images.items():
        jm = b.images[k]
        assert (im.name, im.camera_id) == (jm.name, jm.camera_id)
        np.testing.assert_array_equal(im.qvec, jm.qvec)
        np.testing.assert_array_equal(im.tvec, jm.tvec)
        np.testing.assert_array_equal(im.xys, jm.xys)
        np.testing.assert_array_equal(im.point3D_ids, jm.point3D_ids)
    np.testing.assert_array_equal(a.points.ids, b.points.ids)
    np.testing.assert_array_equal(a.points.xyz, b.points.xyz)
    np.testing.assert_array_equal(a.points.rgb, b.points.rgb)
    np.testing.assert_array_equal(a.points.error, b.points.error)
    for s, t in zip(a.points.tracks, b.points.tracks):
        np.testing.assert_array_equal(s.reshape(-1, 2), t.reshape(-1, 2))


@pytest.mark.parametrize("first,second", [(True, False), (False, True), (True, True), (False, False)])
def test_round_trip_text_and_binary_both_ways(tmp_path, first, second):
    m = _model()
    write_model(m, tmp_path / "a", binary=first)
    a = read_model(tmp_path / "a")
    _assert_same(m, a)
    write_model(a, tmp_path / "b", binary=second)
    _assert_same(m, read_model(tmp_path / "b"))
    assert (tmp_path / "b" / ("images.bin" if second else "images.txt")).is_file()


def test_binary_layout_is_colmaps(tmp_path):
    # hand-check the first bytes against the documented layout: u64 count, i32 id, i32 model, u64 w, u64 h
    m = ColmapModel({7: ColmapCamera(7, "PINHOLE", 640, 480, [1.0, 2.0, 3.0, 4.0])}, {})
    write_model(m, tmp_path, binary=True)
    b = (tmp_path / "cameras.bin").read_bytes()
    assert b[:8] == (1).to_bytes(8, "little") and b[8:12] == (7).to_bytes(4, "little")
    assert b[12:16] == (1).to_bytes(4, "little") and b[16:24] == (640).to_bytes(8, "little")
    assert np.frombuffer(b[32:], "<f8").tolist() == [1.0, 2.0, 3.0, 4.0]


def test_cameras_round_trip_to_1e6(tmp_path):
    scene = make_scene(1, "object")
    cams = make_trajectory(scene, 5, "orbit", 30, 40, seed=1).to(dtype=torch.float64)
    names = [f"f{i}.png" for i in range(5)]
    for binary in (True, False):
        write_model(cameras_to_model(cams, names), tmp_path / str(binary), binary=binary)
        back, bnames, dist = model_to_cameras(read_model(tmp_path / str(binary)))
        assert bnames == names and all(d == {} for d in dist)
        assert torch.allclose(back.w2c, cams.w2c, atol=1e-6) and torch.allclose(back.K, cams.K, atol=1e-6)
        # projections agree too, for points well in front of every camera (near z = 0 they blow up)
        pts = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        uv_a, z = back.project(pts)
        uv_b, _ = cams.project(pts)
        front = z > 0.5
        assert bool(front.any()) and torch.allclose(uv_a[front], uv_b[front], rtol=1e-6, atol=1e-5)


def test_text_reader_skips_comments_and_names_with_spaces(tmp_path):
    (tmp_path / "cameras.txt").write_text("# c\n1 SIMPLE_PINHOLE 10 8 9.5 5 4\n")
    (tmp_path / "images.txt").write_text("# i\n1 1 0 0 0 0 0 1 1 my image.png\n\n")
    m = read_model(tmp_path)
    assert m.images[1].name == "my image.png" and len(m.images[1].xys) == 0
    K = colmap_K(m.cameras[1])
    assert K[0, 0] == 9.5 and K[1, 1] == 9.5 and K[0, 2] == 5 and K[1, 2] == 4


def test_fisheye_refused_with_clear_error():
    cam = ColmapCamera(1, "OPENCV_FISHEYE", 10, 10, [5, 5, 5, 5, 0.1, 0, 0, 0])
    with pytest.raises(ValueError, match="OPENCV_FISHEYE is not supported"):
        colmap_K(cam)


def test_undistort_normalized_inverts_distortion():
    dist = {"k1": -0.2, "k2": 0.05, "p1": 1e-3, "p2": -1e-3}
    xy = torch.rand(100, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) - 0.5
    assert torch.allclose(undistort_normalized(distort_normalized(xy, dist), dist), xy, atol=1e-9)


def test_undistort_image_matches_pinhole_render():
    # ray-cast a procedural scene through a distorted OPENCV camera, undistort, compare to the pinhole render
    scene = make_scene(2, "room")
    cams = make_trajectory(scene, 1, "walk", 48, 64, seed=2)
    dist = {"k1": -0.3, "k2": 0.08, "p1": 1e-3, "p2": -1e-3}
    K = cams.K[0].double()
    ys, xs = torch.meshgrid(
        torch.arange(48, dtype=torch.float64) + 0.5,
        torch.arange(64, dtype=torch.float64) + 0.5,
        indexing="ij",
    )
    xyd = torch.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]], -1)
    xy = undistort_normalized(xyd.reshape(-1, 2), dist)
    d_cam = torch.cat([xy, torch.ones(len(xy), 1, dtype=torch.float64)], -1)
    d_cam = d_cam / d_cam.norm(dim=-1, keepdim=True)
    c2w = cams.c2w[0].double()
    d = (d_cam @ c2w[:3, :3].T).float()
    rgb, _ = render_rays(scene, c2w[:3, 3].float().expand_as(d), d)
    distorted = rgb.T.reshape(3, 48, 64)
    und, valid = undistort_image(distorted, K.numpy(), dist)
    ref = render_views(scene, cams).images[0]
    inner = valid.clone()
    inner[:4], inner[-4:], inner[:, :4], inner[:, -4:] = False, False, False, False
    err = (und - ref).abs().mean(0)[inner]
    assert err.median() < 0.02
    no_fix = (distorted - ref).abs().mean(0)[inner]
    assert no_fix.mean() > 1.5 * err.mean()  # the distortion was real and undistortion removed it


def test_bad_camera_parameters():
    with pytest.raises(ValueError, match="takes 4 parameters"):
        ColmapCamera(1, "PINHOLE", 10, 10, [1, 2, 3])
    with pytest.raises(ValueError, match="unknown COLMAP camera model"):
        ColmapCamera(1, "NOPE", 10, 10, [1])


@pytest.mark.parametrize("name", ["a\tb.png", "two  spaces.png", "tab\t and  more.jpg"])
def test_text_round_trip_keeps_whitespace_in_names(tmp_path, name):
    # issue 21: a tab in a file name became a space after a COLMAP text round trip
    m = ColmapModel({1: ColmapCamera(1, "PINHOLE", 64, 48, [50.0, 50.0, 32.0, 24.0])},
                    {1: ColmapImage(1, np.array([1.0, 0, 0, 0]), np.zeros(3), 1, name, np.zeros((0, 2)),
                                    np.zeros(0, np.int64))})
    write_model(m, tmp_path, binary=False)
    assert read_model(tmp_path).images[1].name == name
