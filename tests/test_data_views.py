"""Views: validation, select, crop/resize keep pixels and rays consistent, save/load."""

from __future__ import annotations

import pytest
import torch

from voxeltto.core import Cameras, backproject_depth
from voxeltto.data import Views, procedural_views


@pytest.fixture(scope="module")
def views():
    return procedural_views(0, 3, 36, 72, "room", "walk")


def _points(v):
    return backproject_depth(v.depths.double(), v.cameras.K.double(), v.cameras.w2c.double())


def test_validation_errors(views):
    with pytest.raises(ValueError, match="images must be"):
        Views(torch.zeros(2, 4, 8, 8), views.cameras[[0, 1]])
    with pytest.raises(ValueError, match="cameras"):
        Views(views.images[:2], views.cameras)
    with pytest.raises(ValueError, match="depths"):
        Views(views.images, views.cameras, torch.zeros(3, 5, 5))
    with pytest.raises(ValueError, match="names"):
        Views(views.images, views.cameras, names=["a"])
    with pytest.raises(ValueError, match="out of range"):
        views.select([5])


def test_select_keeps_order(views):
    s = views.select([2, 0])
    assert s.names == [views.names[2], views.names[0]]
    assert torch.equal(s.images[0], views.images[2]) and torch.equal(s.cameras.w2c[1], views.cameras.w2c[0])


def test_crop_keeps_pixels_and_world_points(views):
    c = views.crop(5, 7, 20, 30)
    assert torch.equal(c.images, views.images[:, :, 5:25, 7:37])
    assert torch.allclose(_points(c), _points(views)[:, 5:25, 7:37], atol=1e-9)
    with pytest.raises(ValueError, match="outside"):
        views.crop(30, 0, 20, 10)


def test_resize_by_odd_factor_keeps_world_points(views):
    # shrinking by 3: output pixel centres land on input pixel centres, so nearest-depth points agree
    r = views.resize(12, 24)
    ref = _points(views)[:, 1::3, 1::3]
    assert torch.allclose(_points(r), ref, atol=1e-5)
    assert r.images.shape == (3, 3, 12, 24) and float(r.images.min()) >= 0


def test_center_crop_resize_intrinsics(views):
    v = views.center_crop_resize(24, 24)  # 36x72 -> centre 36x36 -> 24x24
    K0, K = views.cameras.K[0].double().tolist(), v.cameras.K[0].double().tolist()
    assert K[0][0] == pytest.approx(K0[0][0] * 24 / 36, rel=1e-6)
    assert K[0][2] == pytest.approx((K0[0][2] - 18) * 24 / 36, rel=1e-6)
    assert K[1][2] == pytest.approx(K0[1][2] * 24 / 36, rel=1e-6)


def test_save_load_round_trip(tmp_path, views):
    v = Views(views.images, views.cameras, views.depths, views.names, {"a": 1}, masks=views.depths > 2.0)
    v.save(tmp_path / "v.safetensors")
    w = Views.load(tmp_path / "v.safetensors")
    assert (
        torch.equal(w.images, v.images) and torch.equal(w.depths, v.depths) and torch.equal(w.masks, v.masks)
    )
    assert torch.equal(w.cameras.w2c, v.cameras.w2c) and w.names == v.names and w.meta == {"a": 1}
    (tmp_path / "bad.safetensors").write_bytes(b"\x00" * 20)
    with pytest.raises(ValueError, match="not a valid"):
        Views.load(tmp_path / "bad.safetensors")


def test_cat(views):
    c = Views.cat([views.select([0]), views.select([1, 2])])
    assert torch.equal(c.images, views.images) and c.names == views.names
    assert isinstance(c.cameras, Cameras)
