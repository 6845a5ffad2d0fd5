"""DA3 input preprocessing: sizes, intrinsics, normalisation, pose normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from voxeltto.core.geometry import Sim3, make_w2c, quat_to_rotmat
from voxeltto.vfm.preprocess import (
    imagenet_denormalize,
    normalize_extrinsics,
    preprocess_images,
    target_size,
)


def test_target_sizes_as_da3():
    assert target_size(1920, 1080) == ((504, 284), (504, 280))  # 283.5 -> 284 -> 280
    assert target_size(640, 480) == ((504, 378), (504, 378))
    assert target_size(1000, 1000, method="upper_bound_crop") == ((504, 504), (504, 504))
    assert target_size(600, 400, 300, "lower_bound_crop") == ((450, 300), (448, 294))
    with pytest.raises(ValueError, match="process_res_method"):
        target_size(10, 10, method="fit")


def test_preprocess_intrinsics_follow_the_pixels():
    # a bright dot at a known pixel centre must stay at K-projected coordinates after resizing
    H0, W0 = 300, 500
    img = np.zeros((H0, W0, 3), np.uint8)
    img[149:152, 299:302] = 255  # centre (300.5, 150.5) in pixel-centre coordinates
    K = torch.tensor([[[400.0, 0, 250], [0, 400, 150], [0, 0, 1]]], dtype=torch.float64)
    rgb, norm, K2 = preprocess_images([img], K, process_res=252)
    _, H, W = rgb.shape[1:]
    assert H % 14 == 0 and W % 14 == 0 and W == 252
    torch.testing.assert_close(imagenet_denormalize(norm), rgb, rtol=1e-5, atol=1e-5)
    # ray through (300.5, 150.5) in the original camera -> pixel in the new one
    d = torch.linalg.inv(K[0]) @ torch.tensor([300.5, 150.5, 1.0], dtype=torch.float64)
    p = K2[0].double() @ d
    u, v = float(p[0] / p[2]), float(p[1] / p[2])
    ys, xs = np.nonzero(rgb[0, 0].numpy() > 0.3)
    assert abs(xs.mean() + 0.5 - u) < 0.6 and abs(ys.mean() + 0.5 - v) < 0.6


def test_mixed_sizes_center_cropped():
    imgs = [torch.rand(3, 140, 210), torch.rand(3, 150, 210)]
    K = torch.eye(3).repeat(2, 1, 1)
    rgb, _, K2 = preprocess_images(imgs, K, process_res=210)
    assert rgb.shape[0] == 2 and rgb.shape[-1] % 14 == 0 and rgb.shape[-2] % 14 == 0
    assert K2.shape == (2, 3, 3)


def test_normalize_extrinsics_invariant_to_similarity():
    g = torch.Generator().manual_seed(0)
    w2c = make_w2c(quat_to_rotmat(torch.randn(4, 4, generator=g)), torch.randn(4, 3, generator=g))
    a, scale = normalize_extrinsics(w2c[None])
    torch.testing.assert_close(a[0, 0], torch.eye(4), atol=1e-5, rtol=0)
    R = quat_to_rotmat(torch.tensor([0.3, 0.1, -0.5, 0.8]))
    sim = Sim3(torch.tensor(3.0), R, torch.tensor([1.0, 2, 3]))
    b, scale_b = normalize_extrinsics(sim.apply_w2c(w2c)[None])
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(scale_b, 3 * scale)


def test_load_image_from_path_and_errors(tmp_path):
    from PIL import Image

    from voxeltto.vfm.preprocess import load_image

    arr = (np.arange(20 * 30 * 3) % 256).astype(np.uint8).reshape(20, 30, 3)
    Image.fromarray(arr).save(tmp_path / "a.png")
    rgb, _, K = preprocess_images([str(tmp_path / "a.png")], process_res=30)
    assert K is None and rgb.shape == (1, 3, 14, 28)  # 20 -> 14 (nearer than 28), 30 -> 28
    assert np.array_equal(np.asarray(load_image(tmp_path / "a.png")), arr)
    with pytest.raises(FileNotFoundError):
        load_image(tmp_path / "missing.png")
    with pytest.raises(ValueError, match="unsupported"):
        load_image(42)
    with pytest.raises(ValueError, match="intrinsics"):
        preprocess_images([arr], torch.eye(3).repeat(2, 1, 1))
