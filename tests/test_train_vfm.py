"""VFM mode (small presets only): the losses vanish on a perfect prediction, are invariant to the
prediction's global scale, and grow with errors; a real step reaches the DA3Net weights."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import normalize_to_first_camera
from voxeltto.train.config import ConfigError, ModelSpec, TrainConfig, VFMLossConfig
from voxeltto.train.toy import toy_views
from voxeltto.train.vfm_pretrain import VFMTask, vfm_losses


def _views():
    v = toy_views(3, 3, 28, 28)
    g = torch.Generator().manual_seed(0)
    w2c = v.cameras.w2c.clone()
    w2c[:, :3, 3] += torch.randn(3, 3, generator=g) * 0.5  # non-trivial baseline
    v.cameras = Cameras(w2c, v.cameras.K, 28, 28)
    return v


def _perfect(v, scale: float, rh=8, rw=8):
    """A VFMOutput-like prediction equal to the ground truth in DA3's frame, at global scale 1/scale."""
    w2c_n, sim = normalize_to_first_camera(v.cameras.w2c.double())
    cams = Cameras(w2c_n.float(), v.cameras.K, v.height, v.width)
    depth = v.depths * float(sim.s) / scale
    pe = cams.to_da3_pose_encoding().clone()
    pe[:, :3] /= scale
    o, d = cams.resize(rh, rw).rays()
    ray = torch.cat([d * 2.0, o / scale], -1)  # direction length does not matter
    return SimpleNamespace(depth=depth[None], pose_enc=pe[None], ray=ray[None])


def test_vfm_losses_zero_when_perfect_and_scale_invariant():
    v = _views()
    cfg = VFMLossConfig()
    for scale in (1.0, 0.37, 5.0):
        total, parts = vfm_losses(_perfect(v, scale), v, cfg)
        assert float(total) == pytest.approx(0.0, abs=2e-5), parts


def test_vfm_losses_grow_with_errors():
    v = _views()
    cfg = VFMLossConfig()
    base = _perfect(v, 2.0)
    bad_depth = SimpleNamespace(**vars(base))
    bad_depth.depth = base.depth * (1.0 + 0.2 * torch.rand(base.depth.shape, generator=torch.Generator()
                                                              .manual_seed(1)))
    _, p = vfm_losses(bad_depth, v, cfg)
    assert p["depth"] > 0.02 and p["depth_grad"] > 0.01  # (camera moves too: the fitted scale changed)
    bad_cam = SimpleNamespace(**vars(base))
    bad_cam.pose_enc = base.pose_enc.clone()
    bad_cam.pose_enc[0, 1, :3] += 0.3
    _, p = vfm_losses(bad_cam, v, cfg)
    assert p["camera"] > 0.05 and float(p["depth"]) == pytest.approx(0, abs=1e-5)


def test_vfm_mode_is_for_small_presets_and_separate_from_head_mode():
    with pytest.raises(ConfigError, match="small presets only"):
        VFMTask.from_spec(ModelSpec(kind="vfm", preset="da3-giant"), VFMLossConfig())
    with pytest.raises(ConfigError, match="model.kind 'vfm' needs mode: vfm"):
        TrainConfig.preset("toy").override({"model.kind": "vfm"}).check()
    cfg = TrainConfig.preset("vfm-tiny")
    assert cfg.mode == "vfm" and cfg.model.kind == "vfm" and cfg.data.datasets[0].kind == "procedural"


def test_vfm_task_step_reaches_weights():
    torch.manual_seed(0)
    task = VFMTask.from_spec(ModelSpec(kind="vfm", preset="tiny"), VFMLossConfig())
    loss, parts = task(_views())
    assert torch.isfinite(loss) and set(parts) == {"depth", "depth_grad", "camera", "ray"}
    loss.backward()
    grads = [p.grad for p in task.trainable.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


@pytest.mark.slow
def test_short_vfm_mode_run_lowers_heldout_loss(tmp_path):
    """8 steps of the vfm-tiny recipe (28x28 clips) on procedural scenes lower the held-out loss.
    Observed: 3.30 -> 2.75 (camera 2.20 -> 1.84, ray 1.31 -> 0.91)."""
    from voxeltto.train import train

    cfg = TrainConfig.preset("vfm-tiny").override({
        "run.out_dir": str(tmp_path), "optim.steps": 8, "optim.warmup_steps": 1, "data.height": 28,
        "data.width": 28, "run.val_every": 8, "data.val_clips": 2, "run.progress": False,
        "data.batch_size": 1})
    res = train(cfg)
    v0, v1 = res.val[0], res.val[-1]
    assert v1["loss"] <= 0.9 * v0["loss"], (v0, v1)
    assert v1["camera"] < v0["camera"] and v1["ray"] < v0["ray"], (v0, v1)


def test_vfm_overrides_resize_the_network_and_bad_ones_fail():
    spec = ModelSpec(kind="vfm", preset="tiny", overrides=["embed_dim=48", "num_heads=3"])
    task = VFMTask.from_spec(spec, VFMLossConfig())
    assert task.vfm.cfg.embed_dim == 48 and task.vfm.cfg.num_heads == 3
    with pytest.raises(ConfigError, match="model.overrides"):
        bad = ModelSpec(kind="vfm", preset="tiny", overrides=["no_such_field=1"])
        VFMTask.from_spec(bad, VFMLossConfig())


def test_procedural_source_draws_only_the_named_scene_kinds():
    from voxeltto.train.config import DataConfig, DatasetSpec
    from voxeltto.train.data import build_sources

    (src,) = build_sources(DataConfig(datasets=[DatasetSpec(kind="procedural", scenes=["room"])]))
    kinds = {src.clip(seed, 2, 14, 14).meta.get("scene_kind") for seed in range(3)}
    assert kinds == {"room"}, kinds
    (mixed,) = build_sources(DataConfig(datasets=[DatasetSpec(kind="procedural")]))
    kinds = {mixed.clip(seed, 2, 14, 14).meta.get("scene_kind") for seed in range(3)}
    assert kinds == {"room", "object", "outdoor"}
    with pytest.raises(ConfigError, match="procedural scenes"):
        build_sources(DataConfig(datasets=[DatasetSpec(kind="procedural", scenes=["cave"])]))
