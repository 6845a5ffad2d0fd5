"""``reconstruct --route paper``: the paper's route end to end, and what it changes.

Per deviation of issue 18 that the route covers, a check that it does what the paper says: the head
lifts with the TTO-adapted *predicted* cameras (the default lifts with the given ones), the TTO
settings that ran are PAPER_CHOICES (losses, LoRA placement, no keep_best, no scale fit / refine /
filter), summary.json says which route ran, and the paper's training feeds the head from the
unconstrained VFM.
"""

from __future__ import annotations

import json

import pytest
import torch

from voxeltto.cli.main import main
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.pipeline import ReconstructOptions, load_backend, reconstruct
from voxeltto.tto.config import PAPER_CHOICES

SEED = 77  # an unseen procedural room


@pytest.fixture(scope="module")
def posed():
    scene = make_scene(SEED, "room")
    views = render_views(scene, make_trajectory(scene, 6, "video", 56, 84, seed=SEED))
    views.meta["has_cameras"] = True
    return views


@pytest.fixture(scope="module")
def runs(posed):
    out = {}
    for route in ("default", "paper"):
        backend = load_backend("tiny", None, route=route)
        opt = ReconstructOptions(preset="tiny", tto_steps=3, renderer="R", progress=False, route=route)
        out[route] = (backend, reconstruct(posed, opt, backend=backend))
    return out


def test_paper_route_runs_the_paper_choices(runs):
    backend, rec = runs["paper"]
    for k, v in PAPER_CHOICES.items():
        assert getattr(backend.tto, k) == v, k
    choices = rec.summary["tto"]["choices"]
    assert choices["lift_cameras"] == "predicted" and choices["scale_fit"] == "none"
    assert choices["keep_best"] is False and choices["lora_layers"] == "paper"
    assert choices["rot_loss"] == "chordal" and choices["trans_target"] == "translations"
    assert rec.summary["route"] == "paper"
    d_backend, d_rec = runs["default"]
    assert d_rec.summary["route"] == "default"
    assert d_rec.summary["tto"]["choices"]["lift_cameras"] == d_backend.model.cfg.tto.lift_cameras == "given"
    # the preset keeps what the paper does not state (lr, rank, ...)
    for k in ("lr", "rank", "lambda_pose", "lambda_K"):
        assert getattr(backend.tto, k) == getattr(d_backend.tto, k), k


def test_paper_route_lifts_with_the_adapted_predicted_cameras(posed, runs):
    from voxeltto.metrics import pose_errors

    given = posed.cameras
    _, d_rec = runs["default"]
    _, p_rec = runs["paper"]
    # default: the scene is built from (and its cameras are) the user's cameras, although the
    # adapted prediction still has a pose error
    assert torch.allclose(d_rec.cameras.w2c.double(), given.w2c.double(), atol=1e-5)
    assert d_rec.summary["tto"]["rot_err_deg"]["after"] > 0.01
    # paper: the scene's cameras are the adapted prediction itself, aligned to the user's frame:
    # exactly the cameras whose error the summary reports after TTO
    e = pose_errors(p_rec.cameras, given, align="first_camera")
    assert e["rot_err_deg"]["mean"] == pytest.approx(p_rec.summary["tto"]["rot_err_deg"]["after"], abs=1e-4)
    assert e["trans_err"]["mean"] == pytest.approx(p_rec.summary["tto"]["trans_err"]["after"], abs=1e-5)
    assert e["rot_err_deg"]["mean"] > 0.01  # not the given cameras


def test_cli_route_flag_and_summary(posed, tmp_path, capsys):
    from voxeltto.data.inputs import write_nerfstudio_scene

    tj = write_nerfstudio_scene(posed, tmp_path / "in", depth=False)
    rc = main(["reconstruct", "--images", str(tmp_path / "in" / "images"), "--cameras", str(tj),
               "--route", "paper", "--tto-steps", "2", "--renderer", "R", "--no-report", "--quiet",
               "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "TTO 2 steps (paper route)" in out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["route"] == "paper" and summary["options"]["route"] == "paper"
    assert summary["tto"]["choices"]["lift_cameras"] == "predicted"


def test_paper_training_feeds_the_unconstrained_vfm():
    from pathlib import Path

    from voxeltto.train.config import TrainConfig

    cfg = TrainConfig.preset("paper")
    assert cfg.model.vfm_input == "unposed"
    yaml = TrainConfig.load(Path(__file__).resolve().parents[1] / "configs" / "paper.yaml")
    assert yaml == cfg


def test_camera_enc_route_conditions_the_vfm_and_lifts_with_the_given_cameras(posed, tmp_path, capsys):
    """``--route camera_enc`` (the paper's "Camera Enc." row): no TTO, the given cameras go into the
    VFM's camera encoder, the head lifts with them; summary.json says so."""
    from voxeltto.data.inputs import write_nerfstudio_scene
    from voxeltto.pipeline import load_scene

    backend = load_backend("tiny", None, route="camera_enc")
    calls = []
    hook = backend.model.vfm.cam_enc.register_forward_hook(lambda m, a, o: calls.append(a[0].shape))
    try:
        opt = ReconstructOptions(preset="tiny", renderer="R", progress=False, route="camera_enc")
        rec = reconstruct(posed, opt, backend=backend)
    finally:
        hook.remove()
    assert len(calls) == 1  # one VFM pass, conditioned on the cameras; no TTO pass
    s = rec.summary
    assert s["route"] == "camera_enc" and "tto" not in s
    assert set(s["camera_enc"]) == {"rot_err_deg", "trans_err", "align"}
    # the head lifted with the given cameras: the output cameras are the given ones in their units
    torch.testing.assert_close(rec.cameras.w2c, posed.cameras.w2c.float(), atol=1e-4, rtol=1e-4)
    # and the scene is the model's camera-conditioned forward, mapped to the user's frame
    with torch.no_grad():
        out = backend.model(posed.images, posed.cameras, vfm_input="cameras")
    torch.testing.assert_close(rec.gaussians.means, out.gaussians_user().means, atol=1e-5, rtol=1e-5)
    unposed = backend.predict(posed.images)  # without the cameras the VFM predicts other depth
    assert not torch.allclose(unposed.depth, rec.depth, atol=1e-3, rtol=0.05)

    tj = write_nerfstudio_scene(posed, tmp_path / "in", depth=False)
    argv = ["reconstruct", "--images", str(tmp_path / "in" / "images"), "--cameras", str(tj),
            "--route", "camera_enc", "--renderer", "R", "--no-report", "--quiet",
            "--out", str(tmp_path / "o")]
    assert main(argv) == 0
    assert "camera_enc route (no TTO)" in capsys.readouterr().out
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["route"] == "camera_enc"
    g, cams, _ = load_scene(tmp_path / "o")
    assert abs(len(g) - len(rec.gaussians)) < 0.01 * len(rec.gaussians)  # 8-bit PNG inputs: nearly the same
    # windows: refused with the reason (a one-line CLI error, exit 2)
    assert main([*argv[:-1], str(tmp_path / "w"), "--window", "3", "--overlap", "1"]) == 2
    assert "no windowed form" in capsys.readouterr().err


def test_paper_route_renders_the_median_by_fixed_bisection(posed, runs):
    """The paper's "fixed number of bisection iterations" (§ Stochastic Solid Volume Rendering):
    the posed paper route's depth renders take PAPER_MEDIAN_BISECT bisection steps, summary.json
    records the count, every other route solves the median to convergence."""
    from voxeltto.pipeline.options import PAPER_MEDIAN_BISECT
    from voxeltto.pipeline.scene import render_views as render_scene

    assert PAPER_MEDIAN_BISECT == 12
    assert ReconstructOptions(route="paper").median_steps(True) == 12
    assert ReconstructOptions(route="paper").median_steps(False) == 0  # unposed: the same on every route
    assert ReconstructOptions(route="default").median_steps(True) == 0
    assert ReconstructOptions(route="paper", median_bisect=3).median_steps(True) == 3
    backend, _ = runs["paper"]
    opt = ReconstructOptions(preset="tiny", tto_steps=0, renderer="V", progress=False, route="paper")
    rec = reconstruct(posed, opt, backend=backend)
    assert rec.summary["options"]["median_bisect"] == 12
    _, d12, _ = render_scene(rec.gaussians, rec.cameras, "V", median_bisect=12)
    _, d0, _ = render_scene(rec.gaussians, rec.cameras, "V")
    assert torch.equal(rec.render_depth, d12)
    ok = (d0 > 0) & (d12 > 0)
    diff = (d12 - d0)[ok].abs() / d0[ok]
    assert ok.float().mean() > 0.5 and float(diff.max()) > 0 and float(diff.median()) < 1e-3
