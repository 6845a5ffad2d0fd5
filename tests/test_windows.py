"""Long sequences in windows (voxeltto.pipeline.windows): the plan, one window == one pass (unposed
and posed), the Sim(3) chaining recovers the frame of window 0 exactly when the per-window
predictions are exact up to their own similarity, and a 60-view windowed run through the CLI."""

from __future__ import annotations

import json

import pytest
import torch

from voxeltto.cli.main import main
from voxeltto.core import Cameras, Sim3
from voxeltto.core.errors import ConfigError
from voxeltto.core.geometry import normalize_to_first_camera, rotmat_to_quat
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.pipeline import load_backend
from voxeltto.pipeline.windows import plan_windows, predict_windows

SEED = 515  # an unseen procedural room


def test_plan_windows():
    assert plan_windows(5, 8, 2) == [list(range(5))]
    w = plan_windows(20, 8, 3)
    assert w[0] == list(range(8)) and w[-1][-1] == 19 and all(len(x) == 8 for x in w)
    for a, b in zip(w, w[1:]):
        assert len(set(a) & set(b)) >= 3 and b[0] > a[0]
    assert sorted({i for x in w for i in x}) == list(range(20))
    for bad in ((20, 1, 0), (20, 8, 0), (20, 8, 8)):
        with pytest.raises(ConfigError):
            plan_windows(*bad)


@pytest.fixture(scope="module")
def seq():
    scene = make_scene(SEED, "room")
    return render_views(scene, make_trajectory(scene, 10, "video", 56, 84, seed=SEED))


@pytest.fixture(scope="module")
def backend():
    return load_backend("tiny", None)


def _same_gaussians(a, b, atol=1e-4):
    assert len(a) == len(b)
    for name in ("means", "scales", "opacities", "sh"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=atol, rtol=1e-4)


def test_one_window_is_one_pass_unposed(seq, backend):
    ref = backend.predict(seq.images)
    pred, info = predict_windows(backend, seq.images, [list(range(len(seq)))], progress=False)
    assert info["windows"][0]["lifted"] == len(seq) and "fit" not in info["windows"][0]
    assert pred.voxels == ref.voxels
    _same_gaussians(pred.gaussians, ref.gaussians)
    torch.testing.assert_close(pred.cameras.w2c, ref.cameras.w2c, atol=1e-5, rtol=0)


def test_one_window_is_one_pass_posed(seq, backend):
    ref, _ = backend.optimize(seq.images, seq.cameras, 2, progress=False)
    pred, info = predict_windows(backend, seq.images, [list(range(len(seq)))], seq.cameras, steps=2,
                                 progress=False)
    assert pred.voxels == ref.voxels
    _same_gaussians(pred.gaussians, ref.gaussians)
    torch.testing.assert_close(pred.cameras.w2c, ref.cameras.w2c, atol=1e-4, rtol=0)
    # the output cameras are those it lifted with (the given intrinsics), not the VFM's prediction
    torch.testing.assert_close(pred.cameras.K, ref.cameras.K, atol=1e-4, rtol=0)
    torch.testing.assert_close(pred.cameras.K, seq.cameras.K.float(), atol=1e-4, rtol=0)
    assert info["windows"][0]["tto"]["steps"] == 2
    # so the summary's input-view PSNR (the scene rendered with the output cameras) is the same
    from voxeltto.pipeline.scene import input_metrics as _input_metrics
    from voxeltto.pipeline.scene import render_views

    psnrs = [_input_metrics(render_views(p.gaussians, p.cameras, "R")[0], seq.images.float())["PSNR"]
             for p in (ref, pred)]
    assert abs(psnrs[0] - psnrs[1]) < 0.01 and psnrs[0] > 12, psnrs


def test_chaining_recovers_window_zero_frame(seq, backend, monkeypatch):
    """Each window's "prediction" is the truth in that window's own frame (its first camera =
    identity, its own scale): the chained cameras must be the truth in window 0's frame."""
    true_w2c = seq.cameras.w2c.double()
    model = backend.model
    real = model.run_vfm
    scales = iter([1.0, 2.5, 0.4, 1.7])

    def exact(images, cameras=None):
        out, cams, depth, sim = real(images)
        # which views: match the images to the sequence
        idx = [int(((seq.images - im).abs().flatten(1).sum(1)).argmin()) for im in images]
        w2c_n, s0 = normalize_to_first_camera(true_w2c[idx])
        s = next(scales)
        own = Sim3(torch.tensor(s, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
                   torch.zeros(3, dtype=torch.float64))
        w2c = own.apply_w2c(w2c_n)
        d = seq.depths[idx].double() * float(s0.s) * s
        return out, Cameras(w2c.float(), seq.cameras.K[idx], seq.height, seq.width), d.float(), sim

    monkeypatch.setattr(model, "run_vfm", exact)
    wins = plan_windows(len(seq), 4, 2)
    pred, info = predict_windows(backend, seq.images, wins, progress=False)
    assert len(info["windows"]) == len(wins) > 2
    _, world_to_w0 = normalize_to_first_camera(true_w2c[wins[0]])  # window 0's frame (its scale: 1)
    want = world_to_w0.apply_w2c(true_w2c)
    got = pred.cameras.w2c.double()
    # same relative poses and scale: rotations and centres agree
    dR = got[:, :3, :3] @ want[:, :3, :3].transpose(1, 2)
    q = rotmat_to_quat(dR)
    assert float((2 * torch.acos(q[:, 0].abs().clamp(max=1))).max()) < 1e-3
    c_got = -(got[:, :3, :3].transpose(1, 2) @ got[:, :3, 3:])[..., 0]
    c_want = -(want[:, :3, :3].transpose(1, 2) @ want[:, :3, 3:])[..., 0]
    assert float((c_got - c_want).norm(dim=1).max()) < 1e-3 * float(c_want.norm(dim=1).max())
    for w in info["windows"][1:]:  # float32 depth: residuals at rounding level
        assert w["fit"]["median_residual"] < 1e-5 * w["fit"]["scene_scale"] * 100
        assert w["fit"]["points"] > 100


def test_sixty_views_windowed_through_the_cli(tmp_path, capsys):
    from voxeltto.data.inputs import write_nerfstudio_scene

    scene = make_scene(SEED + 1, "room")
    views = render_views(scene, make_trajectory(scene, 60, "video", 28, 42, seed=SEED + 1))
    tj = write_nerfstudio_scene(views, tmp_path / "in", depth=False)
    for posed, out in ((False, tmp_path / "unposed"), (True, tmp_path / "posed")):
        argv = ["reconstruct", "--images", str(tmp_path / "in" / "images"), "--window", "16",
                "--overlap", "4", "--tto-steps", "1", "--renderer", "R", "--no-report", "--quiet",
                "--out", str(out)]
        if posed:
            argv += ["--cameras", str(tj)]
        assert main(argv) == 0, capsys.readouterr().err
        s = json.loads((out / "summary.json").read_text())
        ws = s["windows"]["windows"]
        assert len(ws) == len(plan_windows(60, 16, 4)) and sum(w["lifted"] for w in ws) == 60
        assert s["counts"]["views"] == 60 and len(list((out / "depth").glob("*.npy"))) == 60
        if posed:
            assert "tto" in s and all("tto" in w for w in ws)
            # each window's own depth-scale fit; the per-view factors over all 60 views at once
            assert all("scale_fit" in w for w in ws)
            fit = s["windows"]["lift"]["depth_scale_fit"]
            assert len(fit["per_window"]) == len(ws) and len(fit["per_view"]["scales"]) == 60
        else:
            assert all("fit" in w for w in ws[1:])
