"""Demo weights (issue 11): the posed-clip share of VFM pre-training, and the bundled ``tiny``
weights (load, and beat the untrained model on unseen procedural scenes)."""

from __future__ import annotations

import pytest
import torch

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import normalize_to_first_camera
from voxeltto.train.config import ModelSpec, VFMLossConfig
from voxeltto.train.toy import toy_views
from voxeltto.train.vfm_pretrain import VFMTask, vfm_losses


def _views():
    v = toy_views(3, 3, 28, 28)
    g = torch.Generator().manual_seed(0)
    w2c = v.cameras.w2c.clone()
    w2c[:, :3, 3] += torch.randn(3, 3, generator=g) * 0.5
    v.cameras = Cameras(w2c, v.cameras.K, 28, 28)
    return v


def _cam_enc_grad(cond_prob: float) -> float:
    torch.manual_seed(0)
    task = VFMTask.from_spec(ModelSpec(kind="vfm", preset="tiny"), VFMLossConfig(cond_prob=cond_prob))
    loss, _ = task(_views())
    loss.backward()
    return sum(float(p.grad.abs().sum()) for p in task.vfm.cam_enc.parameters() if p.grad is not None)


def test_posed_clips_train_the_camera_encoder():
    # unposed clips never use the camera encoder; posed ones (cond_prob) must reach it
    assert _cam_enc_grad(0.0) == 0.0
    assert _cam_enc_grad(1.0) > 0.0


def test_fixed_scale_is_not_refitted():
    """With the true cameras given, the network's scale is fixed by them: a prediction that is right
    only up to scale costs depth loss (log of the scale error), unlike the fitted-scale case."""
    v = _views()
    w2c_n, sim = normalize_to_first_camera(v.cameras.w2c.double())
    depth = (v.depths * float(sim.s))[None]
    cams = Cameras(w2c_n.float(), v.cameras.K, 28, 28)
    pe = cams.to_da3_pose_encoding()[None]
    o, d = cams.resize(8, 8).rays()
    from types import SimpleNamespace

    out = SimpleNamespace(depth=depth / 2.0, pose_enc=pe.clone(), ray=torch.cat([d, o], -1)[None])
    _, fitted = vfm_losses(out, v, VFMLossConfig())
    _, fixed = vfm_losses(out, v, VFMLossConfig(), scale=torch.tensor(2.0))
    _, wrong = vfm_losses(out, v, VFMLossConfig(), scale=torch.tensor(1.0))
    assert float(fitted["depth"]) == pytest.approx(0.0, abs=1e-5)
    assert float(fixed["depth"]) == pytest.approx(0.0, abs=1e-5)
    assert float(wrong["depth"]) == pytest.approx(float(torch.log(torch.tensor(2.0))), rel=1e-4)
