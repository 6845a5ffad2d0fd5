"""Browser viewer: packing, the HTTP routes, and real headless-Chromium screenshots.

The screenshot tests place two Gaussians with known colours in front of a known camera and check
the rendered peaks land on the projected pixels with the composited colour, and that the falloff
one sigma away matches the EWA footprint: a blank or misprojected page fails.
"""

from __future__ import annotations

import json
import math
import urllib.request

import numpy as np
import pytest
import torch
from PIL import Image

from voxeltto.core import Cameras, Gaussians, intrinsics_matrix, rgb_to_sh
from voxeltto.viewer import (
    find_chromium,
    make_server,
    pack_gaussians,
    screenshot,
    serve_in_thread,
    unpack_splats,
    write_static_viewer,
)

BG = 20  # the page's background grey, 0..255
F, W, H, Z, SIGMA, OPACITY = 200.0, 320, 240, 3.0, 0.2, 0.95
COLOURS = torch.tensor([[1.0, 0.1, 0.1], [0.1, 1.0, 0.1]])


def two_splats() -> tuple[Gaussians, Cameras]:
    means = torch.tensor([[-0.5, 0.0, Z], [0.5, 0.0, Z]])
    g = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]] * 2), torch.full((2, 3), SIGMA),
                  torch.full((2,), OPACITY), rgb_to_sh(COLOURS)[:, None, :])
    K = intrinsics_matrix(torch.tensor([F]), torch.tensor([F]), torch.tensor([W / 2]), torch.tensor([H / 2]))
    return g, Cameras(torch.eye(4)[None], K, H, W)


def test_pack_layout_decodes_independently():
    g, _ = two_splats()
    g.quats[1] = torch.tensor([math.cos(0.3), 0.0, math.sin(0.3), 0.0])  # rotate about y by 0.6 rad
    g.scales[1] = torch.tensor([0.1, 0.2, 0.3])
    rows = unpack_splats(pack_gaussians(g))
    assert rows.shape == (2, 13)
    np.testing.assert_allclose(rows[:, :3], g.means.numpy(), atol=1e-7)
    c, s = math.cos(0.6), math.sin(0.6)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    cov = R @ np.diag([0.01, 0.04, 0.09]) @ R.T
    np.testing.assert_allclose(rows[1, 3:9], cov[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]], atol=1e-6)
    np.testing.assert_allclose(rows[:, 9:12], COLOURS.numpy(), atol=1e-6)
    np.testing.assert_allclose(rows[:, 12], OPACITY, atol=1e-7)


def test_pack_drops_invisible_and_rejects_bad_buffers():
    g, cam = two_splats()
    g.opacities[0] = 0.001
    assert unpack_splats(pack_gaussians(g)).shape == (1, 13)
    with pytest.raises(ValueError, match="52-byte rows"):
        unpack_splats(b"\0" * 51)
    g.opacities[:] = 0.0
    with pytest.raises(ValueError, match="transparent"):
        make_server(g, cam)


def test_server_routes():
    g, cam = two_splats()
    srv, url = serve_in_thread(g, cam)
    try:
        meta = json.loads(urllib.request.urlopen(url + "scene.json", timeout=10).read())
        data = urllib.request.urlopen(url + "scene.bin", timeout=10).read()
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(url + "nope", timeout=10)
    finally:
        srv.shutdown()
        srv.server_close()
    assert meta["count"] == 2 and len(data) == 2 * 52
    assert meta["camera"]["fy"] == F and meta["camera"]["R"] == torch.eye(3).tolist()
    assert "webgl2" in page and "scene.bin" in page


def _check_shot(path):
    a = np.asarray(Image.open(path).convert("RGB")).astype(float)
    assert a.shape == (H, W, 3)
    assert np.abs(a[H - 60:H - 30, W - 30:] - BG).max() <= 1, "background is not the page's grey"
    for k, x in enumerate((-0.5, 0.5)):
        u, v = F * x / Z + W / 2, H / 2  # expected centre in pixel coordinates (centres at +0.5)
        excess = a[..., k] - a[..., 1 - k]
        iy, ix = np.unravel_index(np.argmax(excess), excess.shape)
        assert abs(ix + 0.5 - u) <= 1.5 and abs(iy + 0.5 - v) <= 1.5, (k, ix, iy, u, v)
        peak = OPACITY * 255 * COLOURS[k].numpy() + (1 - OPACITY) * BG
        np.testing.assert_allclose(a[iy, ix], peak, atol=4)
        # one screen-space sigma to the right: alpha falls to o * exp(-1/2)
        sig = math.sqrt((F * SIGMA / Z) ** 2 + 0.3)
        alpha = OPACITY * math.exp(-0.5 * ((ix + 0.5 + round(sig) - u) / sig) ** 2)
        expected = alpha * 255 * float(COLOURS[k, k]) + (1 - alpha) * BG
        assert abs(a[iy, ix + round(sig), k] - expected) <= 8
    return a


needs_chromium = pytest.mark.skipif(
    find_chromium() is None,
    reason="headless Chromium not found: `apt-get install -y chromium` (Debian) to run the viewer test",
)


@needs_chromium
def test_served_viewer_screenshot(tmp_path):
    g, cam = two_splats()
    srv, url = serve_in_thread(g, cam)
    try:
        shot = screenshot(url, tmp_path / "served.png", width=W, height=H)
    finally:
        srv.shutdown()
        srv.server_close()
    a = _check_shot(shot)
    assert (np.abs(a - BG).sum(-1) > 30).mean() > 0.01  # clearly not blank


@needs_chromium
def test_static_offline_viewer_screenshot(tmp_path):
    g, cam = two_splats()
    page = write_static_viewer(tmp_path / "viewer.html", g, cam)
    _check_shot(screenshot(page.as_uri(), tmp_path / "static.png", width=W, height=H))
