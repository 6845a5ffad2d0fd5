"""Robust image loading: bit depths, modes, alpha, EXIF, size policies, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from voxeltto.io.images import (
    fit_to_size,
    list_images,
    load_depth_png,
    load_image,
    load_images,
    save_depth_png,
    save_image,
    transform_K,
)


def _rgb(h=6, w=8, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_8bit_rgb_exact(tmp_path):
    a = _rgb()
    Image.fromarray(a).save(tmp_path / "a.png")
    img = load_image(tmp_path / "a.png")
    assert img.shape == (3, 6, 8) and img.dtype == torch.float32
    assert torch.equal((img * 255).round().to(torch.uint8).permute(1, 2, 0), torch.from_numpy(a))


def test_16bit_grayscale_and_grayscale(tmp_path):
    g16 = np.random.default_rng(1).integers(0, 65536, size=(5, 7), dtype=np.uint16)
    Image.fromarray(g16).save(tmp_path / "g16.png")
    img = load_image(tmp_path / "g16.png")
    assert torch.allclose(img[0].double(), torch.from_numpy(g16 / 65535.0), atol=1e-6)
    assert torch.equal(img[0], img[1]) and torch.equal(img[1], img[2])
    g8 = _rgb()[..., 0]
    Image.fromarray(g8).save(tmp_path / "g8.png")
    assert torch.allclose(
        load_image(tmp_path / "g8.png")[2].double(), torch.from_numpy(g8 / 255.0), atol=1e-6
    )


def test_rgba_composited_over_background(tmp_path):
    a = np.zeros((4, 4, 4), np.uint8)
    a[..., 0] = 200
    a[..., 3] = np.array([0, 85, 170, 255], np.uint8)[None, :]
    Image.fromarray(a, "RGBA").save(tmp_path / "a.png")
    img, alpha = load_image(tmp_path / "a.png", return_alpha=True)
    al = torch.tensor([0, 85, 170, 255]) / 255.0
    assert torch.allclose(alpha[0], al, atol=1e-6)
    assert torch.allclose(img[0, 0], 200 / 255.0 * al + (1 - al), atol=1e-6)  # white background
    assert torch.allclose(img[1, 0], 1 - al, atol=1e-6)
    black = load_image(tmp_path / "a.png", background=0.0)
    assert torch.allclose(black[0, 0], 200 / 255.0 * al, atol=1e-6)


def test_palette_image(tmp_path):
    Image.fromarray(_rgb()).convert("P").save(tmp_path / "p.png")
    img = load_image(tmp_path / "p.png")
    assert img.shape == (3, 6, 8)


@pytest.mark.parametrize("ext", ["png", "jpg"])
def test_exif_orientation_applied(tmp_path, ext):
    a = np.zeros((16, 24, 3), np.uint8)
    a[:, 12:] = 255  # right half white
    a[:8, :12] = 128  # top-left quarter grey
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to view"
    im.save(tmp_path / f"o.{ext}", exif=exif.tobytes(), **({"quality": 100} if ext == "jpg" else {}))
    img = load_image(tmp_path / f"o.{ext}")
    assert img.shape == (3, 24, 16)  # shown rotated
    plain = torch.from_numpy(a / 255.0).permute(2, 0, 1).float()
    expect = torch.rot90(plain, k=-1, dims=(1, 2))  # 90 degrees clockwise
    tol = 1e-6 if ext == "png" else 0.03  # JPEG noise only
    assert (img - expect).abs().mean() < tol


@pytest.mark.parametrize(
    "content,match",
    [
        (b"", "not a readable image|corrupt"),
        (b"hello, not an image", "not a readable image"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 30, "corrupt|not a readable"),
    ],
)
def test_non_images_raise_naming_the_file(tmp_path, content, match):
    p = tmp_path / "bad.png"
    p.write_bytes(content)
    with pytest.raises(ValueError, match=match) as e:
        load_image(p)
    assert "bad.png" in str(e.value)


def test_truncated_files_raise(tmp_path):
    for ext in ("png", "jpg"):
        Image.fromarray(_rgb(64, 64)).save(tmp_path / f"t.{ext}")
        data = (tmp_path / f"t.{ext}").read_bytes()
        (tmp_path / f"t.{ext}").write_bytes(data[: len(data) // 2])
        with pytest.raises(ValueError, match=f"t.{ext}"):
            load_image(tmp_path / f"t.{ext}")
    with pytest.raises(ValueError, match="does not exist"):
        load_image(tmp_path / "missing.png")


def test_size_policies(tmp_path):
    Image.fromarray(_rgb(8, 16)).save(tmp_path / "a.png")
    Image.fromarray(_rgb(8, 16, 1)).save(tmp_path / "b.png")
    Image.fromarray(_rgb(16, 32, 2)).save(tmp_path / "c.png")  # same aspect, larger
    Image.fromarray(_rgb(16, 16, 3)).save(tmp_path / "d.png")  # other aspect
    files = list_images(tmp_path)
    assert [f.name for f in files] == ["a.png", "b.png", "c.png", "d.png"]
    imgs, tfs, _, _ = load_images(files[:3])
    assert imgs.shape == (3, 3, 8, 16) and tfs[2].orig_h == 16
    with pytest.raises(ValueError, match="aspect ratio") as e:
        load_images(files)
    assert "d.png" in str(e.value)
    with pytest.raises(ValueError, match="differ in size"):
        load_images(files[:3], size_policy="error")
    imgs, tfs, _, _ = load_images(files, size_policy="center_crop")
    assert imgs.shape == (4, 3, 8, 16)
    assert (tfs[3].top, tfs[3].crop_h, tfs[3].crop_w) == (4, 8, 16)


def test_transform_K_matches_pixel_mapping():
    img = torch.rand(3, 30, 40)
    _, (tf,) = fit_to_size([img], ["x"], size=(10, 10), size_policy="center_crop")
    K = torch.tensor([[50.0, 0, 20.0], [0, 50.0, 15.0], [0, 0, 1]], dtype=torch.float64)
    K2 = transform_K(K, tf)
    # the original pixel coordinate (u, v) maps to ((u - left) * s, (v - top) * s)
    s = 10 / 30
    assert torch.allclose(
        K2, torch.tensor([[50 * s, 0, (20 - 5) * s], [0, 50 * s, 15 * s], [0, 0, 1]], dtype=torch.float64)
    )


def test_skip_unreadable_is_explicit_and_reported(tmp_path):
    Image.fromarray(_rgb()).save(tmp_path / "a.png")
    (tmp_path / "b.png").write_bytes(b"junk")
    files = list_images(tmp_path)
    with pytest.raises(ValueError, match="b.png"):
        load_images(files)
    imgs, _, ok, errors = load_images(files, skip_unreadable=True)
    assert len(imgs) == 1 and len(errors) == 1 and "b.png" in errors[0]


def test_save_round_trips(tmp_path):
    g = torch.Generator().manual_seed(0)
    img = torch.rand(3, 5, 6, generator=g)
    save_image(tmp_path / "x.png", img)
    assert torch.allclose(load_image(tmp_path / "x.png"), img, atol=0.5 / 255 + 1e-6)
    d = torch.rand(5, 6, generator=g) * 10
    save_depth_png(tmp_path / "d.png", d, 1000.0)
    ref = ((d.double() * 1000).round() / 1000).float()  # the writer rounds in float64
    assert torch.allclose(load_depth_png(tmp_path / "d.png", 1000.0), ref, atol=1e-6)
    with pytest.raises(ValueError, match="16 bits"):
        save_depth_png(tmp_path / "e.png", d * 1000, 1000.0)


def _png16(path, a):
    """A minimal 16-bit PNG encoder (filter 0), since Pillow cannot write 48/64-bit colour."""
    import struct
    import zlib

    h, w, c = a.shape
    raw = b"".join(b"\x00" + a[y].astype(">u2").tobytes() for y in range(h))

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 16, {3: 2, 4: 6}[c], 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    )


def test_16bit_colour_png_at_8bit_precision(tmp_path):
    # documented: Pillow decodes 16-bit colour at 8-bit precision; values must still be right
    a = np.random.default_rng(3).integers(0, 65536, size=(5, 6, 3)).astype(np.uint16)
    _png16(tmp_path / "c.png", a)
    img = load_image(tmp_path / "c.png")
    assert np.abs(img.permute(1, 2, 0).double().numpy() - a / 65535.0).max() <= 1 / 255 + 1e-6
    a4 = np.concatenate([a, np.full((5, 6, 1), 65535, np.uint16)], -1)
    _png16(tmp_path / "c4.png", a4)  # opaque RGBA16
    assert torch.allclose(load_image(tmp_path / "c4.png"), img, atol=1e-6)
