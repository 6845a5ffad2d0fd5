"""The path-traced generator (voxeltto.data.pathtraced) at tiny sizes: the OpenCV <-> Mitsuba
camera mapping (an emissive sphere's centroid against the OpenCV projection, with an off-centre
principal point and a non-square image), the depth AOV converted to camera z (a tilted plane
against analytic z, the sky 0), the sRGB encoding, determinism by seed, and the output layout read
back by Views.load and the camera-file loader."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mitsuba")

from voxeltto.data.pathtraced import generate, glue, shapes  # noqa: E402


@pytest.fixture(scope="module")
def mp():
    from voxeltto.data import pathtraced

    return pathtraced


@pytest.fixture(scope="module")
def mi(mp):
    return mp.setup_mitsuba(1)


def _camera(mp, height, width, dx=0.0, dy=0.0):
    w2c = mp.look_at([1.0, 1.5, -3.0], [0.2, 0.6, 0.5], roll=0.1)
    f = 0.9 * width
    K = np.array([[f, 0.0, width / 2 + dx], [0.0, f, height / 2 + dy], [0.0, 0.0, 1.0]])
    return w2c, K


@pytest.mark.parametrize("dx,dy", [(0.0, 0.0), (3.0, -2.0), (-2.5, 1.5)])
def test_emissive_sphere_lands_on_the_opencv_projection(mp, mi, dx, dy):
    H, W = 32, 40
    w2c, K = _camera(mp, H, W, dx, dy)
    X = np.array([0.4, 0.8, 0.45])
    Xc = w2c[:3, :3] @ X + w2c[:3, 3]
    uv = (K @ Xc)[:2] / Xc[2]
    r = 0.08
    scene = generate.emissive_ball_scene(mi, X, r)
    img = mp.render_linear(mi, scene, w2c, K, H, W, spp=64)[..., 0]
    v, u = np.mgrid[0:H, 0:W] + 0.5
    cen = np.array([(img * u).sum(), (img * v).sum()]) / img.sum()
    assert np.linalg.norm(cen - uv) < 0.5, (cen, uv)
    dep = mp.render_depth(mi, scene, w2c, K, H, W)
    j, i = int(cen[1]), int(cen[0])
    assert dep[j, i] > 0
    assert abs(dep[j, i] - (Xc[2] - r)) / Xc[2] < 0.01  # the sphere's front: its centre's z - r
    d = np.linalg.inv(K) @ np.array([i + 0.5, j + 0.5, 1.0])  # exact: the ray through pixel (i, j)
    dn = d / np.linalg.norm(d)
    b = dn @ Xc
    z_hit = (b - math.sqrt(b * b - (Xc @ Xc - r * r))) * dn[2]
    assert abs(dep[j, i] - z_hit) / z_hit < 1e-4
    assert (dep[img == 0] == 0).all()  # nothing else in the scene: depth 0 around the sphere


def test_depth_aov_is_converted_to_camera_z_on_a_tilted_plane(mp, mi):
    H = W = 32
    w2c, K = _camera(mp, H, W, 1.5, -1.0)
    n = np.array([0.3, -0.4, -1.0])
    n /= np.linalg.norm(n)  # plane normal in camera space
    p0 = np.array([0.2, -0.1, 4.0])  # a point of it in camera space
    h = float(n @ p0)
    R_c2w = w2c[:3, :3].T
    n_w = R_c2w @ n
    p0_w = R_c2w @ (p0 - w2c[:3, 3])
    eu = np.cross(n_w, [0.0, 1.0, 0.0])
    eu /= np.linalg.norm(eu)
    ev = np.cross(n_w, eu)
    quad = shapes._quad(p0_w, eu, ev, 1.2, 50.0, {"type": "diffuse"})  # 2.4 m wide: misses the image sides
    scene = mi.load_dict(
        {"type": "scene", "integrator": {"type": "path", "max_depth": 1}, "p": glue._to_mitsuba(mi, quad)}
    )
    z = mp.render_depth(mi, scene, w2c, K, H, W)
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    z_true = h / (rays @ n)
    X = rays * z_true[..., None]
    inside = np.abs((X - p0) @ (w2c[:3, :3] @ eu)) < 1.2 - 1e-3
    outside = np.abs((X - p0) @ (w2c[:3, :3] @ eu)) > 1.2 + 1e-3
    assert inside.mean() > 0.3 and outside.mean() > 0.1
    rel = np.abs(z[inside] - z_true[inside]) / z_true[inside]
    assert rel.max() < 0.005, rel.max()
    assert (z[outside] == 0).all()  # no surface: depth 0


def test_srgb_encoding_matches_mitsuba_bitmap(mp, mi):
    lin = np.random.default_rng(0).uniform(0.0, 1.3, (8, 8, 3)).astype(np.float32)
    ours = np.round(mp.linear_to_srgb(lin) * 255)
    bmp = mi.Bitmap(lin).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True)
    assert np.abs(ours - np.array(bmp).astype(np.float64)).max() <= 1


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.shape == b.shape and bool((a == b).all())
    return a == b


@pytest.mark.parametrize("kind", ["room", "object", "outdoor"])
def test_scenes_and_cameras_are_deterministic_by_seed(mp, kind):
    seed = mp.scene_seed(kind, 0)
    a, b = mp.make_scene_spec(kind, seed), mp.make_scene_spec(kind, seed)
    c = mp.make_scene_spec(kind, seed + 1)
    assert _same(a, b) and not _same(a, c)
    wa, Ka = mp.make_cameras(a, 6, 32)
    wb, Kb = mp.make_cameras(b, 6, 32)
    assert np.array_equal(wa, wb) and np.array_equal(Ka, Kb)
    assert not np.array_equal(wa, mp.make_cameras(c, 6, 32)[0])
    # rigid OpenCV cameras, the focal length stated, a smooth path
    R = wa[:, :3, :3]
    assert np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() < 1e-5
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-5)
    assert np.allclose(Ka[:, 0, 0], mp.FOCAL_FRACTION * 32) and np.allclose(Ka[:, :2, 2], 16.0)
    centres = -np.einsum("nji,nj->ni", R, wa[:, :3, 3])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert steps.max() < 3.0 * np.median(steps) + 1e-6


def test_render_is_deterministic_by_seed(mp, mi):
    spec = mp.make_scene_spec("object", mp.scene_seed("object", 0))
    scene = mp.load_scene(mi, spec)
    w2c, K = mp.make_cameras(spec, 2, 16)
    a = mp.render_linear(mi, scene, w2c[0], K[0], 16, 16, spp=4, seed=3)
    b = mp.render_linear(mi, scene, w2c[0], K[0], 16, 16, spp=4, seed=3)
    c = mp.render_linear(mi, scene, w2c[0], K[0], 16, 16, spp=4, seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.isfinite(a).all() and a.max() > 0


@pytest.mark.parametrize("kind", ["room", "object", "outdoor"])
def test_every_kind_renders_finite_with_depth(mp, mi, kind):
    spec = mp.make_scene_spec(kind, mp.scene_seed(kind, 1))
    scene = mp.load_scene(mi, spec)
    w2c, K = mp.make_cameras(spec, 3, 16)
    img = mp.render_linear(mi, scene, w2c[1], K[1], 16, 16, spp=2)
    dep = mp.render_depth(mi, scene, w2c[1], K[1], 16, 16)
    assert np.isfinite(img).all() and img.mean() > 0
    assert (dep >= 0).all() and (dep > 0).mean() > (0.6 if kind != "outdoor" else 0.2)


def test_choose_exposure_and_parse_spp(mp):
    lin = np.random.default_rng(1).uniform(0.0, 0.2, (4, 8, 8, 3))
    s = mp.choose_exposure(lin, 0.45)
    assert abs(mp.linear_to_srgb(s * lin).mean() - 0.45) < 1e-3
    bright, lit = lin.copy(), lin.copy()
    bright[:, 0, :6] = 2.0  # ~10 % bright pixels: the exposure is capped so that <= 3 % clip...
    s2 = mp.choose_exposure(bright, 0.45)
    assert s2 == pytest.approx(0.5, rel=1e-6) and s2 < s
    lit[:, 0, :6] = 0.0  # ...unless they are emitters (absent from `lit`): the mean decides
    s3 = mp.choose_exposure(bright, 0.45, lit=lit)
    assert s3 > s2 and abs(mp.linear_to_srgb(s3 * bright).mean() - 0.45) < 1e-3
    assert mp.parse_spp("16") == {"room": 16, "object": 16, "outdoor": 16}
    assert mp.parse_spp("room=9") == {**mp.DEFAULT_SPP, "room": 9}
    with pytest.raises(ValueError):
        mp.parse_spp("garden=4")
    assert len({mp.scene_seed(k, i) for k in mp.KINDS for i in range(3)}) == 9


def test_output_layout_reads_back(mp, tmp_path):
    import torch

    from voxeltto.data.inputs import load_cameras_file, load_input
    from voxeltto.data.views import Views

    out = tmp_path / "object_0"
    seed = mp.scene_seed("object", 0)
    meta = mp.render_scene(
        "object", seed, out, res=24, n_views=6, spp=4, preview_res=12, preview_spp=2, log=lambda *_: None
    )
    v = Views.load(out / "views.safetensors")
    assert len(v) == 6 and (v.height, v.width) == (24, 24)
    assert v.depths is not None and v.depths.shape == (6, 24, 24) and (v.depths > 0).float().mean() > 0.6
    assert torch.isfinite(v.images).all() and 0.0 <= float(v.images.min()) and float(v.images.max()) <= 1.0
    m = v.meta
    assert m["input_views"] == [0, 2, 4] and m["test_views"] == [1, 3, 5]
    assert m["kind"] == "object" and m["seed"] == seed and m["spp"] == 4
    assert m["generator"] == mp.GENERATOR and m["generator_version"] == mp.GENERATOR_VERSION
    assert isinstance(m["noise_floor_db"], float) and m["noise_floor_db"] > 0
    assert m == json.loads(json.dumps(meta, default=str))
    pngs = sorted(p.name for p in (out / "images").iterdir())
    assert pngs == ["frame_00000.png", "frame_00002.png", "frame_00004.png"]
    cams, names = load_cameras_file(out / "cameras.json")
    inp = v.select(m["input_views"])
    assert [Path(n).stem for n in names] == inp.names
    assert torch.allclose(cams.w2c, inp.cameras.w2c, atol=1e-6) and torch.allclose(cams.K, inp.cameras.K)
    loaded = load_input(out / "images", out / "cameras.json")
    assert torch.allclose(loaded.cameras.w2c.float(), inp.cameras.w2c, atol=1e-6)
    assert (loaded.images - inp.images).abs().max() <= 0.5 / 255 + 1e-6
    # complete: a second run with the same settings skips it
    assert generate._complete(out, seed, 4, 24, 6) and not generate._complete(out, seed, 8, 24, 6)
