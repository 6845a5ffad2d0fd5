"""CLI helpers: depth colourisation, GIF/MP4 writing, fly-through trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image

from voxeltto.cli.trajectory import focus_point, interpolate_trajectory, orbit_trajectory
from voxeltto.core import Cameras, intrinsics_matrix, look_at_w2c, rotation_angle_deg
from voxeltto.io import media
from voxeltto.io.media import colorize_depth, to_uint8, write_video


def ring_cameras(n=6, r=3.0, h=0.5, w=32, hgt=24):
    eyes = [torch.tensor([r * math.cos(a), -h, r * math.sin(a)], dtype=torch.float64)
            for a in torch.linspace(0, 2 * math.pi, n + 1)[:-1].tolist()]
    w2c = torch.stack([look_at_w2c(e, torch.zeros(3, dtype=torch.float64),  # world up -y: image y is +y
                                   up=torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)) for e in eyes])
    K = intrinsics_matrix(*(torch.full((n,), v, dtype=torch.float64) for v in (30.0, 30.0, w / 2, hgt / 2)))
    return Cameras(w2c, K, hgt, w)


def test_colorize_depth_ends_and_invalid():
    d = torch.linspace(1.0, 5.0, 50).reshape(5, 10)
    d[0, 0] = float("nan")
    d[0, 1] = 0.0
    out = colorize_depth(d, lo=1.0, hi=5.0)
    assert out.dtype == np.uint8 and out.shape == (5, 10, 3)
    assert (out[0, :2] == 0).all()
    np.testing.assert_array_equal(out[-1, -1], (media._ANCHORS[-1] * 255 + 0.5).astype(np.uint8))
    np.testing.assert_array_equal(colorize_depth(torch.ones(2, 2), lo=1.0, hi=2.0)[0, 0],
                                  (media._ANCHORS[0] * 255 + 0.5).astype(np.uint8))
    assert colorize_depth(torch.zeros(3, 3)).max() == 0


def test_to_uint8_layouts():
    x = torch.tensor([0.0, 0.5, 1.0, 2.0]).reshape(1, 1, 4).expand(3, 1, 4)
    np.testing.assert_array_equal(to_uint8(x)[0, :, 0], [0, 128, 255, 255])


def test_gif_roundtrip_and_mp4_fallback(tmp_path, monkeypatch):
    frames = torch.zeros(3, 3, 6, 8)
    for k in range(3):
        frames[k, k] = 1.0  # red, green, blue frames
    monkeypatch.setattr(media, "video_encoder", lambda: None)
    out = write_video(tmp_path / "fly.mp4", frames, fps=10)
    assert out.suffix == ".gif" and out.is_file() and not (tmp_path / "fly.mp4").exists()
    im = Image.open(out)
    got = []
    for k in range(im.n_frames):
        im.seek(k)
        got.append(np.asarray(im.convert("RGB")))
    assert len(got) == 3
    for k in range(3):
        assert (got[k][..., k] == 255).all() and (np.delete(got[k], k, axis=-1) == 0).all()
    with pytest.raises(ValueError, match="no frames"):
        write_video(tmp_path / "x.gif", [])


@pytest.mark.skipif(media.video_encoder() is None, reason="imageio-ffmpeg not installed (MP4 optional)")
def test_mp4_when_encoder_present(tmp_path):
    out = write_video(tmp_path / "fly.mp4", torch.rand(4, 3, 16, 16))
    assert out.suffix == ".mp4" and out.stat().st_size > 0


def test_focus_point_and_orbit():
    cams = ring_cameras()
    np.testing.assert_allclose(focus_point(cams).numpy(), [0, 0, 0], atol=1e-9)
    orb = orbit_trajectory(cams, 12)
    assert len(orb) == 12
    c = orb.centers
    np.testing.assert_allclose(c[:, [0, 2]].norm(dim=-1).numpy(), 3.0, atol=1e-9)
    np.testing.assert_allclose(c[:, 1].numpy(), -0.5, atol=1e-9)
    np.testing.assert_allclose(c[0].numpy(), cams.centers[0].numpy(), atol=1e-9)
    uv, z = orb.project(torch.zeros(1, 3, dtype=torch.float64))
    np.testing.assert_allclose(uv[:, 0].numpy(), [[16.0, 12.0]] * 12, atol=1e-9)  # centre in view
    assert (z > 0).all()
    # consecutive frames 30 degrees apart around the axis
    d = rotation_angle_deg(orb.R[:-1], orb.R[1:])
    assert float(d.min()) > 5 and float(d.max()) < 31


def test_interpolate_passes_through_views():
    cams = ring_cameras(4)
    traj = interpolate_trajectory(cams, 7)  # frames 0, 2, 4, 6 are the inputs
    for i in range(4):
        np.testing.assert_allclose(traj.w2c[2 * i].numpy(), cams.w2c[i].numpy(), atol=1e-9)
    half = rotation_angle_deg(traj.R[1:2], cams.R[0:1])
    full = rotation_angle_deg(cams.R[1:2], cams.R[0:1])
    np.testing.assert_allclose(float(half), float(full) / 2, atol=1e-6)
    with pytest.raises(ValueError, match="at least 2"):
        interpolate_trajectory(cams[0], 5)
