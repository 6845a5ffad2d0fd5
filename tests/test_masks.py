"""``reconstruct --masks`` / ``--mask-color``: masked pixels are not lifted and not scored.

The removal test is exact: with the geometry oracle (true depth and cameras, the demo's
backend), every pixel whose true surface point lies inside a box B is masked in every view, so no
lifted point lies in B and no Gaussian centre may lie in B shrunk by the decoder's reach (its
offsets stay within a few voxels of the voxel centre); without the masks B holds many."""

# ruff: noqa: F811 (the fixtures come from test_reliability, by name)
from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from test_reliability import _fast_render, cli, data, one_line_user_error, save_images, views  # noqa: F401
from voxeltto.core.geometry import backproject_depth


@pytest.fixture(scope="module")
def posed():
    from voxeltto.data import procedural_views

    return procedural_views(13, n_views=4, height=56, width=84, kind="room")


def _box_mask(v, lo, hi):
    """(N, H, W) bool: True where the pixel's true surface point is outside the box [lo, hi]."""
    X = backproject_depth(v.depths.double(), v.cameras.K.double(), v.cameras.w2c.double())
    inside = ((X >= torch.tensor(lo)) & (X <= torch.tensor(hi))).all(-1)
    return ~inside


def _inside(g, lo, hi, margin):
    lo, hi = torch.tensor(lo) + margin, torch.tensor(hi) - margin
    return int(((g.means.double() >= lo) & (g.means.double() <= hi)).all(-1).sum())


def test_a_masked_box_holds_no_gaussian(posed):
    from voxeltto.cli.demo import GroundTruthDepthBackend
    from voxeltto.data.views import Views
    from voxeltto.pipeline import ReconstructOptions, load_backend, reconstruct

    X = backproject_depth(posed.depths.double(), posed.cameras.K.double(), posed.cameras.w2c.double())
    c = X[0, 28, 42]  # the surface point at view 0's image centre, and a box around it
    half = 0.15 * float((X.reshape(-1, 3).amax(0) - X.reshape(-1, 3).amin(0)).norm())
    lo, hi = (c - half).tolist(), (c + half).tolist()
    keep = _box_mask(posed, lo, hi)
    assert 0.02 < float((~keep).float().mean()) < 0.8  # the box is a real part of every view set
    backend = load_backend("tiny", None)
    opts = ReconstructOptions(preset="tiny", tto_steps=0, progress=False)
    runs = {}
    for name, m in (("all", None), ("masked", keep)):
        meta = {**posed.meta, "has_cameras": True}
        v = Views(posed.images, posed.cameras, posed.depths, posed.names, meta, m)
        oracle = GroundTruthDepthBackend(backend.model, posed.depths).prepare(posed.cameras)
        runs[name] = reconstruct(v, opts, backend=oracle)
    vs = float(runs["all"].summary["counts"]["voxels"])
    assert runs["masked"].summary["counts"]["voxels"] < vs
    g_all, g_masked = runs["all"].gaussians, runs["masked"].gaussians
    margin = 0.05 * half
    assert _inside(g_all, lo, hi, margin) > 100
    assert _inside(g_masked, lo, hi, margin) == 0
    # the input-view metrics leave the masked pixels out: the same renders score on the kept ones
    from voxeltto.pipeline.scene import input_metrics as _input_metrics

    r = runs["masked"].renders
    noisy = torch.where(keep[:, None], posed.images, torch.rand_like(posed.images))
    clean = _input_metrics(r, posed.images, keep)
    assert _input_metrics(r, noisy, keep) == pytest.approx(clean)
    assert _input_metrics(r, noisy)["PSNR"] != pytest.approx(clean["PSNR"])  # unmasked, the noise counts


def _mask_png(path, m):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((m.numpy() * 255).astype(np.uint8)).save(path)


def test_mask_files_are_checked_before_any_work(data, views, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("voxeltto.pipeline.run.load_backend", lambda *a, **k: pytest.fail("model loaded"))
    names = sorted(p.name for p in (data / "images").iterdir())
    base = ["reconstruct", "--weights", "random", "--quiet", "--images", data / "images"]
    md = tmp_path / "m"
    _mask_png(md / names[0], torch.ones(10, 10, dtype=torch.bool))
    rc, _, err = cli([*base, "--masks", md, "--out", tmp_path / "o"], capsys)
    one_line_user_error(rc, err, ["10x10", "size"])
    for n in names:
        _mask_png(md / n, torch.ones(views.height, views.width, dtype=torch.bool))
    (md / names[1]).unlink()
    rc, _, err = cli([*base, "--masks", md, "--out", tmp_path / "o"], capsys)
    one_line_user_error(rc, err, ["no mask for", names[1]])
    _mask_png(md / names[1], torch.zeros(views.height, views.width, dtype=torch.bool))
    rc, _, err = cli([*base, "--masks", md, "--out", tmp_path / "o"], capsys)
    one_line_user_error(rc, err, ["keep no pixel", names[1]])
    rc, _, err = cli([*base, "--mask-color", "300,0,0", "--out", tmp_path / "o"], capsys)
    one_line_user_error(rc, err, ["--mask-color"])
    assert not (tmp_path / "o").exists()


def test_mask_color_drops_a_constant_background(tmp_path, views, capsys):
    from voxeltto.data.inputs import apply_masks, load_input

    imgs = views.images.clone()
    imgs[:, :, :, : views.width // 4] = torch.tensor([0.0, 1.0, 0.0])[:, None, None]  # a green strip
    save_images(tmp_path / "g", imgs)
    v = apply_masks(load_input(str(tmp_path / "g")), None, (0.0, 1.0, 0.0))
    assert v.masks is not None and not bool(v.masks[:, :, : views.width // 4].any())
    assert v.meta["masked_fraction"] == pytest.approx([0.25] * len(v), abs=0.02)
    rc, _, err = cli(["reconstruct", "--weights", "random", "--preset", "tiny", "--quiet", "--no-report",
                      "--images", tmp_path / "g", "--mask-color", "0,255,0", "--out", tmp_path / "o"], capsys)
    assert rc == 0, err


@pytest.mark.parametrize("posed_run", [False, True])
def test_masks_through_the_windowed_route(data, views, tmp_path, capsys, posed_run):
    names = sorted(p.name for p in (data / "images").iterdir())
    md = tmp_path / "m"
    for n in names:  # keep the left half
        m = torch.zeros(views.height, views.width, dtype=torch.bool)
        m[:, : views.width // 2] = True
        _mask_png(md / n, m)
    argv = ["reconstruct", "--weights", "random", "--preset", "tiny", "--quiet", "--no-report",
            "--images", data / "images", "--masks", md, "--window", "2", "--overlap", "1",
            "--tto-steps", "1", "--out", tmp_path / "o"]
    if posed_run:
        argv[-2:-2] = ["--cameras", data / "cameras.json"]
    rc, _, err = cli(argv, capsys)
    assert rc == 0, err
    import json

    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert "windows" in s and s["counts"]["gaussians"] > 0
    depth = np.load(tmp_path / "o" / "depth" / f"{names[0].rsplit('.', 1)[0]}.npy")
    assert np.isnan(depth[:, -3:]).all()  # the masked right half has no depth
