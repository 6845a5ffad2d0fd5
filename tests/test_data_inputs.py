"""load_input: images + transforms.json / COLMAP / nothing; matching and size rules."""

from __future__ import annotations

import json

import pytest
import torch

from voxeltto.data import load_input, procedural_views
from voxeltto.data.inputs import detect_cameras_format
from voxeltto.io.colmap import cameras_to_model, write_model
from voxeltto.io.images import save_depth_png, save_image
from voxeltto.io.nerfstudio import write_transforms


@pytest.fixture(scope="module")
def views():
    return procedural_views(21, 3, 20, 30, "object", "orbit")


def _write_images(views, d, names=None):
    names = names or [f"im{i}.png" for i in range(len(views))]
    for i, n in enumerate(names):
        save_image(d / n, views.images[i])
    return names


def _same(a, b):
    assert torch.allclose(a.cameras.w2c.double(), b.cameras.w2c.double(), rtol=1e-6, atol=1e-6)
    assert torch.allclose(a.cameras.K.double(), b.cameras.K.double(), rtol=1e-6, atol=1e-6)


def test_nerfstudio_transforms(tmp_path, views):
    names = _write_images(views, tmp_path / "images")
    frame_extra = []
    for i in range(len(views)):
        save_depth_png(tmp_path / "depth" / f"d{i}.png", views.depths[i], 1000.0)
        frame_extra.append({"depth_file_path": f"depth/d{i}.png"})
    write_transforms(
        tmp_path / "transforms.json", views.cameras, [f"images/{n}" for n in names], frame_extra=frame_extra
    )
    for cams in (tmp_path / "transforms.json", tmp_path):
        v = load_input(tmp_path / "images", cams)
        _same(v, views)
        assert v.names == names and v.meta["has_cameras"]
        assert torch.allclose(v.depths.double(), (views.depths.double() * 1000).round() / 1000, atol=1e-6)
    assert detect_cameras_format(tmp_path) == "nerfstudio"


def test_blender_style_camera_angle_x(tmp_path, views):
    _write_images(views, tmp_path)
    c2w = views.cameras.to_opengl_c2w()
    fx = float(views.cameras.K[0, 0, 0])
    angle = 2 * torch.atan(torch.tensor(30 / 2 / fx)).item()
    data = {
        "camera_angle_x": angle,
        "frames": [{"file_path": f"im{i}.png", "transform_matrix": c2w[i].tolist()} for i in range(3)],
    }
    (tmp_path / "transforms_train.json").write_text(json.dumps(data))
    v = load_input(tmp_path, tmp_path / "transforms_train.json")
    assert torch.allclose(v.cameras.K[:, 0, 0], views.cameras.K[:, 0, 0], rtol=1e-5)
    assert torch.allclose(v.cameras.K[:, 0, 2], torch.full((3,), 15.0))  # centre by default


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_model(tmp_path, views, binary):
    names = _write_images(views, tmp_path / "images")
    write_model(cameras_to_model(views.cameras, names), tmp_path / "sparse" / "0", binary=binary)
    for cams in (tmp_path / "sparse" / "0", tmp_path):
        v = load_input(tmp_path / "images", cams)
        _same(v, views)
        assert torch.allclose(v.images, (views.images * 255).round() / 255, atol=1e-6)
    assert detect_cameras_format(tmp_path / "sparse" / "0") == "colmap"


def test_unmatched_images_and_cameras(tmp_path, views):
    names = _write_images(views, tmp_path / "images")
    write_model(cameras_to_model(views.cameras[[0, 1]], names[:2]), tmp_path / "m")
    with pytest.raises(ValueError, match="no camera for image") as e:
        load_input(tmp_path / "images", tmp_path / "m")
    assert "im2.png" in str(e.value)
    v = load_input(tmp_path / "images", tmp_path / "m", skip_unmatched=True)
    assert v.names == names[:2] and any("im2.png" in s for s in v.meta["skipped"])
    # explicit file list: cameras of files not listed are simply unused
    v = load_input([tmp_path / "images" / "im1.png"], tmp_path / "m")
    assert v.names == ["im1.png"]
    write_model(cameras_to_model(views.cameras, names + ["extra.png"][:0]), tmp_path / "m2")
    (tmp_path / "images" / "im2.png").unlink()
    with pytest.raises(ValueError, match="has no image"):
        load_input(tmp_path / "images", tmp_path / "m2")


def test_larger_image_same_aspect_rescales_intrinsics(tmp_path, views):
    names = _write_images(views, tmp_path / "images")
    big = torch.nn.functional.interpolate(views.images[1:2], size=(40, 60), mode="bilinear")[0]
    save_image(tmp_path / "images" / names[1], big)  # a full-resolution copy of view 1
    write_model(cameras_to_model(views.cameras, names), tmp_path / "m")
    v = load_input(tmp_path / "images", tmp_path / "m")
    assert v.images.shape[-2:] == (20, 30)
    _same(v, views)


def test_folder_without_cameras(tmp_path, views):
    _write_images(views, tmp_path)
    (tmp_path / "notes.txt").write_text("not an image")  # ignored by extension
    v = load_input(tmp_path)
    assert len(v) == 3 and v.meta["has_cameras"] is False
    assert torch.equal(v.cameras.w2c, torch.eye(4).expand(3, 4, 4))
    (tmp_path / "bad.jpg").write_bytes(b"xx")
    with pytest.raises(ValueError, match="bad.jpg"):
        load_input(tmp_path)
    assert len(load_input(tmp_path, skip_unreadable=True)) == 3


def test_bad_cameras_argument(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_input(tmp_path, tmp_path / "nope.json")
    (tmp_path / "cams.yaml").write_text("x")
    with pytest.raises(ValueError, match="unknown cameras format"):
        load_input(tmp_path, tmp_path / "cams.yaml")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="neither a COLMAP model nor"):
        load_input(tmp_path, tmp_path / "empty")


def test_our_cameras_json(tmp_path, views):
    from voxeltto.io.cameras_json import write_cameras_json

    names = _write_images(views, tmp_path / "images")
    write_cameras_json(tmp_path / "cameras.json", views.cameras, names)
    assert detect_cameras_format(tmp_path / "cameras.json") == "cameras_json"
    v = load_input(tmp_path / "images", tmp_path / "cameras.json")
    _same(v, views)
    assert v.names == names and v.meta["has_cameras"]


def test_scene_writers_round_trip(tmp_path, views):
    from voxeltto.data.inputs import write_colmap_scene, write_nerfstudio_scene

    root = write_colmap_scene(views, tmp_path / "c", binary=False)
    _same(load_input(root / "images", root), views)
    tf = write_nerfstudio_scene(views, tmp_path / "n")
    v = load_input(tf.parent / "images", tf)
    _same(v, views)
    assert torch.allclose(v.depths.double(), (views.depths.double() * 1000).round() / 1000, atol=1e-6)
