"""Browser viewer: the routes, the page, the vendored bundle's provenance, and real headless-Chromium
stills of the Spark renderer.

The still tests place Gaussians with known colours in front of a known camera: the peaks must land
on the projected pixels with the composited colour and a footprint of the projected size (a blank,
misprojected or mis-scaled page fails), and a Gaussian whose colour varies with the view direction
(SH band 1) must show, from two orbit positions, the colours the project's own SH evaluation
gives for those directions (a viewer that draws only the DC term, or with a flipped SH sign, fails).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from voxeltto.core import Cameras, Gaussians, intrinsics_matrix, rgb_to_sh
from voxeltto.core.errors import InputError
from voxeltto.core.sh import eval_sh
from voxeltto.viewer import (
    find_chromium,
    make_server,
    scene_bytes,
    scene_meta,
    screenshot,
    serve_in_thread,
    write_static_viewer,
)
from voxeltto.viewer import page as page_mod

BG = 20  # the page's background grey, 0..255
F, W, H, Z, SIGMA, OPACITY = 200.0, 320, 240, 3.0, 0.2, 0.95
COLOURS = torch.tensor([[1.0, 0.1, 0.1], [0.1, 1.0, 0.1]])
WEB = Path(__file__).resolve().parents[1] / "web" / "viewer"


def _camera() -> Cameras:
    K = intrinsics_matrix(torch.tensor([F]), torch.tensor([F]), torch.tensor([W / 2]), torch.tensor([H / 2]))
    return Cameras(torch.eye(4)[None], K, H, W)


def two_splats() -> tuple[Gaussians, Cameras]:
    means = torch.tensor([[-0.5, 0.0, Z], [0.5, 0.0, Z]])
    g = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]] * 2), torch.full((2, 3), SIGMA),
                  torch.full((2,), OPACITY), rgb_to_sh(COLOURS)[:, None, :])
    return g, _camera()


SH_RED = 0.8  # band-1 coefficient of the "x" basis function, red channel


def sh_splat() -> tuple[Gaussians, Cameras]:
    """One grey Gaussian on the optical axis whose red varies with the view direction's x."""
    sh = torch.zeros(1, 4, 3)
    sh[0, 0] = rgb_to_sh(torch.tensor([0.5, 0.5, 0.5]))
    sh[0, 3, 0] = SH_RED  # 3DGS order: (dc, -C1 y, C1 z, -C1 x)
    g = Gaussians(torch.tensor([[0.0, 0.0, Z]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), SIGMA),
                  torch.full((1,), OPACITY), sh)
    return g, _camera()


def test_meta_and_refusals():
    g, cam = two_splats()
    meta = scene_meta(g, cam)
    assert meta["count"] == 2 and meta["file"] == "scene.ply" and meta["type"] == "ply"
    assert meta["camera"]["fy"] == F and meta["camera"]["R"] == torch.eye(3).tolist()
    g.opacities[:] = 0.001
    with pytest.raises(InputError, match="transparent"):
        make_server(g, cam)
    with pytest.raises(InputError, match="no Gaussians"):
        scene_meta(g.select(torch.zeros(2, dtype=torch.bool)))
    with pytest.raises(InputError, match="format"):
        scene_bytes(two_splats()[0], "splat")


def test_server_routes():
    g, cam = two_splats()
    own = scene_bytes(g, "ply")  # what a scene folder holds
    srv, url = serve_in_thread(g, cam, data=own)
    try:
        meta = json.loads(urllib.request.urlopen(url + "scene.json", timeout=10).read())
        data = urllib.request.urlopen(url + meta["file"], timeout=10).read()
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        bundle = urllib.request.urlopen(url + page_mod.BUNDLE_NAME, timeout=10).read().decode()
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(url + "nope", timeout=10)
    finally:
        srv.shutdown()
        srv.server_close()
    assert data == own and data.startswith(b"ply\n")
    assert f'<script src="{page_mod.BUNDLE_NAME}"></script>' in page and "VOXELTTO_SCENE" not in page
    assert bundle == page_mod.bundle_js() and "SplatMesh" in bundle


def test_static_page_embeds_scene_safely(tmp_path):
    g, cam = two_splats()
    path = write_static_viewer(tmp_path / "v.html", g, cam)
    text = path.read_text()
    # two scripts, each closed once: the embedded scene and the inline bundle
    assert text.lower().count("</script>") == 2 and '<script src=' not in text
    assert page_mod._json_in_script({"k": "</script><!--"}) == '{"k": "<\\/script><\\u0021--"}'
    assert json.loads(page_mod._json_in_script({"k": "</script><!--"})) == {"k": "</script><!--"}


def test_bundle_is_built_from_the_pinned_sources(tmp_path):
    """The vendored bundle is exactly what ``npm ci && npm run build`` in web/viewer makes."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("Node.js and npm are needed to rebuild the viewer bundle: apt-get install -y nodejs npm")
    if not (WEB / "node_modules" / ".bin" / "esbuild").exists():
        p = subprocess.run(["npm", "ci", "--no-audit", "--no-fund", "--ignore-scripts"], cwd=WEB,
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
    out = tmp_path / "bundle.js"
    p = subprocess.run(["node_modules/.bin/esbuild", "viewer.js", "--bundle", "--minify", "--format=iife",
                        "--legal-comments=none", "--target=es2020", f"--outfile={out}"],
                       cwd=WEB, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    build = json.loads((WEB / "package.json").read_text())["scripts"]["build"]
    assert "--legal-comments=none --target=es2020" in build  # the same flags as here
    assert out.read_bytes() == (Path(page_mod.__file__).parent / "vendor" / page_mod.BUNDLE_NAME).read_bytes()


def _check_shot(path):
    a = np.asarray(Image.open(path).convert("RGB")).astype(float)
    assert a.shape == (H, W, 3)
    assert np.abs(a[H - 60:H - 30, W - 30:] - BG).max() <= 1, "background is not the page's grey"
    sig = math.sqrt((F * SIGMA / Z) ** 2 + 0.3)  # screen-space sigma, px (EWA + 0.3 px^2)
    for k, x in enumerate((-0.5, 0.5)):
        u, v = F * x / Z + W / 2, H / 2  # expected centre in pixel coordinates (centres at +0.5)
        excess = a[..., k] - a[..., 1 - k]
        iy, ix = np.unravel_index(np.argmax(excess), excess.shape)
        assert abs(ix + 0.5 - u) <= 1.5 and abs(iy + 0.5 - v) <= 1.5, (k, ix, iy, u, v)
        peak = OPACITY * 255 * COLOURS[k].numpy() + (1 - OPACITY) * BG
        np.testing.assert_allclose(a[iy, ix], peak, atol=4)
        # the footprint: the radius where the splat's own channel falls to half its excess over
        # the background is the Gaussian's 1.177 sigma, within 20 % (Spark's kernel is a little wider)
        row = a[iy, ix:, k] - BG
        half = int(np.argmax(row < 0.5 * row[0]))
        assert 0.8 * 1.177 * sig <= half <= 1.2 * 1.177 * sig, (half, 1.177 * sig)
    return a


needs_chromium = pytest.mark.skipif(
    find_chromium() is None,
    reason="headless Chromium not found: `apt-get install -y chromium` (Debian) to run the viewer test",
)


@needs_chromium
def test_served_viewer_draws_the_scene_ply(tmp_path):
    g, cam = two_splats()
    srv, url = serve_in_thread(g, cam)
    try:
        shot = screenshot(url, tmp_path / "served.png", width=W, height=H)
    finally:
        srv.shutdown()
        srv.server_close()
    _check_shot(shot)


@needs_chromium
def test_static_offline_viewer_draws_the_embedded_spz(tmp_path):
    g, cam = two_splats()
    page = write_static_viewer(tmp_path / "viewer.html", g, cam, fmt="spz")
    _check_shot(screenshot(page.as_uri(), tmp_path / "static.png", width=W, height=H))


def _expected_red(yaw: float) -> float:
    """The pixel at the splat's centre seen from the orbit at ``yaw`` about it (the page's orbit:
    eye = target + dist (back cos yaw + right sin yaw), target the splat, dist Z)."""
    eye = torch.tensor([Z * math.sin(yaw), 0.0, Z - Z * math.cos(yaw)], dtype=torch.float64)
    d = torch.tensor([0.0, 0.0, Z], dtype=torch.float64) - eye
    g, _ = sh_splat()
    rgb = eval_sh(g.sh.double(), (d / d.norm())[None], 1)[0].clamp(0, 1)
    return float(OPACITY * 255 * rgb[0] + (1 - OPACITY) * BG)


@needs_chromium
@pytest.mark.parametrize("fmt", ["ply", "spz"])
def test_view_dependent_colour_follows_the_sh(tmp_path, fmt):
    g, cam = sh_splat()
    page = write_static_viewer(tmp_path / "sh.html", g, cam, fmt=fmt)
    reds = {}
    for yaw in (-0.6, 0.6):
        shot = screenshot(page.as_uri(), tmp_path / f"sh{yaw}.png", width=W, height=H,
                          steps=[f"voxelttoSetView({yaw}, 0)"])
        a = np.asarray(Image.open(shot).convert("RGB")).astype(float)
        centre = a[H // 2 - 2:H // 2 + 2, W // 2 - 2:W // 2 + 2].mean((0, 1))
        reds[yaw] = centre[0]
        assert abs(centre[0] - _expected_red(yaw)) <= 6, (fmt, yaw, centre, _expected_red(yaw))
        assert abs(centre[1] - (OPACITY * 127.5 + (1 - OPACITY) * BG)) <= 4  # green: the DC term only
    assert abs(reds[0.6] - reds[-0.6]) > 60  # about 2 x 0.8 x C1 x sin(0.6) x 0.95 x 255 apart
