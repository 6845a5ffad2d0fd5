"""VoxelTTO.forward(..., vfm_input="unposed"): the posed inference path without TTO (unposed VFM,
depth scale fitted to the given cameras, lifted with them), as head training can use it."""

from __future__ import annotations

import pytest
import torch

from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.head.normalize import normalize_cameras
from voxeltto.model import VoxelTTO


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = VoxelTTO.from_preset("tiny").eval()
    scene = make_scene(5, "room")
    views = render_views(scene, make_trajectory(scene, 3, "video", 28, 42, seed=5))
    return model, views


def test_unposed_lift_uses_the_given_cameras_in_the_head_frame(setup):
    model, v = setup
    with torch.no_grad():
        out = model(v.images, v.cameras, vfm_input="unposed")
    want, sim = normalize_cameras(v.cameras)
    assert torch.allclose(out.cameras.w2c, want.w2c, atol=1e-5)
    assert float(out.normalization.s) == pytest.approx(float(sim.s), rel=1e-5)
    # back in user units the cameras are the given ones, whatever the VFM predicted
    assert torch.allclose(out.cameras_user().w2c, v.cameras.w2c, atol=1e-4)
    assert len(out.gaussians) > 0 and torch.isfinite(out.gaussians.means).all()


def test_unposed_lift_trains_the_head_only(setup):
    from voxeltto.train.config import ConfigError
    from voxeltto.train.task import VoxelTTOTask

    model, v = setup
    task = VoxelTTOTask(model, "R", vfm_input="unposed").train()
    pred = task(v)
    (pred.rgb.mean() + pred.depth[pred.depth_valid].mean()).backward()
    head_grads = [p.grad for p in model.head.parameters() if p.grad is not None]
    assert head_grads and all(torch.isfinite(g).all() for g in head_grads)
    assert all(p.grad is None for p in model.vfm.parameters())
    model.zero_grad(set_to_none=True)
    with pytest.raises(ConfigError, match="vfm_input"):
        VoxelTTOTask(model, "R", vfm_input="posed")
    with pytest.raises(ValueError, match="vfm_input"):
        model(v.images, v.cameras, vfm_input="nope")


def test_backend_tto_does_not_leak_into_the_next_scene(setup):
    """After a posed reconstruction (TTO adapters fitted) the same backend predicts the next scene
    exactly as a fresh one does."""
    from voxeltto.pipeline import VoxelTTOBackend

    model, v = setup
    be = VoxelTTOBackend(model)
    before = be.predict_cameras(v.images)
    be.optimize(v.images, v.cameras, 3, progress=False)
    after = be.predict_cameras(v.images)
    assert torch.equal(before.w2c, after.w2c) and torch.equal(before.K, after.K)


def test_target_views_are_held_out_of_the_input_and_rendered(setup):
    """data.target_views: the model sees the context views only; every view is rendered, the
    held-out ones from the context's Gaussians at their own cameras, with no VFM depth there."""
    from voxeltto.render import render
    from voxeltto.train.config import ConfigError, TrainConfig
    from voxeltto.train.task import VoxelTTOTask

    model, v = setup
    task = VoxelTTOTask(model, "R", target_views=1).eval()
    assert task.split(3) == ([0, 2], [1]) and task.split(5) == ([0, 1, 3, 4], [2])
    assert VoxelTTOTask(model, "R", target_views=2).split(5) == ([0, 2, 4], [1, 3])
    assert task.split(2) == ([0, 1], [])  # too few views to hold one out
    with torch.no_grad():
        pred = task(v)
        out = model(v.images[[0, 2]], v.cameras[[0, 2]])
        cams = out.normalization.apply_w2c(v.cameras.w2c)
        from voxeltto.core.cameras import Cameras

        ref = render(out.gaussians, Cameras(cams, v.cameras.K, v.height, v.width), mode="R")
    assert pred.rgb.shape == v.images.shape
    assert torch.allclose(pred.rgb, ref.rgb, atol=1e-5)
    assert torch.isnan(pred.vfm_depth[1]).all() and torch.isfinite(pred.vfm_depth[[0, 2]]).any()
    with pytest.raises(ConfigError, match="target_views"):
        TrainConfig.preset("tiny-head").override({"data.target_views": 5}).check()
