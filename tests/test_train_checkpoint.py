"""Checkpoints (atomic, keep-last-k, weights_only), RNG capture, config and preflight failures."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

from voxeltto.core.config import ConfigError
from voxeltto.core.distributed import DistInfo
from voxeltto.train import checkpoint as ck
from voxeltto.train.config import TrainConfig
from voxeltto.train.loop import preflight

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _weights(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"a.weight": torch.randn(3, 4, generator=g), "a.bias": torch.randn(3, generator=g)}


def test_save_load_roundtrip_prune_and_latest(tmp_path):
    root = tmp_path / "checkpoints"
    opt_state = {"state": {0: {"exp_avg": torch.ones(2)}},
                 "param_groups": [{"lr": 0.1, "betas": (0.9, 0.99)}]}
    for step in (2, 4, 6, 8):
        ck.save_checkpoint(root, step, _weights(step), {"optimizer": opt_state, "rng": [ck.capture_rng()]},
                           {"model": {"kind": "toy"}}, keep_last=2)
    assert [p.name for p in ck.list_checkpoints(root)] == ["step_00000006", "step_00000008"]
    assert ck.latest_checkpoint(root).name == "step_00000008"
    c = ck.load_checkpoint(root)  # a run's checkpoints folder resolves to its latest
    assert c.step == 8 and c.meta["params"]["a.weight"] == [3, 4]
    assert torch.equal(c.weights["a.weight"], _weights(8)["a.weight"])
    assert torch.equal(c.state["optimizer"]["state"][0]["exp_avg"], torch.ones(2))
    assert not [p for p in root.iterdir() if p.name.startswith(".")]


def test_failed_save_leaves_previous_checkpoint(tmp_path, monkeypatch):
    root = tmp_path / "ck"
    ck.save_checkpoint(root, 1, _weights(1), {}, {})

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(ck.torch, "save", boom)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(root, 2, _weights(2), {}, {})
    assert [p.name for p in ck.list_checkpoints(root)] == ["step_00000001"]
    assert ck.latest_checkpoint(root).name == "step_00000001"
    assert sorted(p.name for p in root.iterdir()) == ["latest", "step_00000001"]  # no temp left


class _Evil:  # any object outside the weights_only allow-list must be refused, not unpickled
    pass


def test_state_file_is_loaded_weights_only(tmp_path):
    root = tmp_path / "ck"
    path = ck.save_checkpoint(root, 3, _weights(), {"x": 1}, {})
    torch.save({"step": 3, "format": ck.FORMAT, "obj": _Evil()}, path / ck.STATE)
    with pytest.raises(ck.CheckpointError, match="unreadable training state"):
        ck.load_checkpoint(path)
    (path / ck.WEIGHTS).write_bytes(b"not safetensors")
    with pytest.raises(ck.CheckpointError, match="unreadable safetensors"):
        ck.load_checkpoint(path)
    with pytest.raises(ck.CheckpointError, match="not found"):
        ck.load_checkpoint(tmp_path / "nope")


def test_rng_capture_restore_roundtrip():
    state = ck.capture_rng()
    a = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    ck.restore_rng(state)
    b = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


def test_check_compatible_names_the_problem():
    m = torch.nn.Linear(4, 3)
    ck.check_compatible({"weight": torch.zeros(3, 4), "bias": torch.zeros(3)}, m)
    with pytest.raises(ck.CheckpointError, match=r"weight \(5, 4\) vs model \(3, 4\)"):
        ck.check_compatible({"weight": torch.zeros(5, 4), "bias": torch.zeros(3)}, m)
    with pytest.raises(ck.CheckpointError, match="1 missing key"):
        ck.check_compatible({"weight": torch.zeros(3, 4)}, m)


def test_config_files_match_presets():
    for name in ("paper", "tiny-head", "toy", "vfm-tiny"):
        assert TrainConfig.load(CONFIGS / f"{name}.yaml") == TrainConfig.preset(name)
        TrainConfig.preset(name).check()


@pytest.mark.parametrize("override, message", [
    (["optim.lr=-1"], "optim.lr must be > 0"),
    (["optim.warmup_steps=50", "optim.steps=10"], "warmup_steps"),
    (["data.batch_size=3", "optim.accum_steps=2"], "divisible"),
    (["data.min_frames=5", "data.max_frames=2"], "min_frames"),
    (["data.height=8"], "SSIM window"),
    (["loss.rgb=0", "loss.ssim=0", "loss.depth=0", "loss.align=0"], "nothing to train"),
    (["run.keep_last=0"], "keep_last"),
])
def test_bad_configs_fail_with_message(override, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig.preset("toy").override(override).check()


def test_unknown_keys_and_types_fail():
    with pytest.raises(ConfigError, match="no field 'lrr'"):
        TrainConfig.preset("toy").override(["optim.lrr=1"])
    with pytest.raises(ConfigError, match="expected a number"):
        TrainConfig.preset("toy").override(["optim.lr=fast"])


def _info():
    return DistInfo()


def test_preflight_rejects_bad_paths_and_checkpoints_before_anything_is_written(tmp_path):
    out = tmp_path / "run"
    cfg = TrainConfig.preset("toy").override({"run.out_dir": str(out)})
    bad = cfg.override({"data.datasets": [{"kind": "views", "path": str(tmp_path / "missing")}]})
    with pytest.raises(ConfigError, match="does not exist"):
        preflight(bad, _info())
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="no \\*.safetensors"):
        preflight(cfg.override({"data.datasets": [{"kind": "views", "path": str(empty)}]}), _info())
    with pytest.raises(ConfigError, match="unknown dataset kind 're10k'"):
        preflight(cfg.override({"data.datasets": [{"kind": "re10k", "path": str(empty)}]}), _info())
    with pytest.raises(ConfigError, match=r"datasets\[0\] \(dl3dv"):
        preflight(cfg.override({"data.datasets": [{"kind": "dl3dv", "path": str(empty)}]}), _info())
    from voxeltto.train.logging import tensorboard_available

    if not tensorboard_available():  # an optional extra: without it the config must fail early
        with pytest.raises(ConfigError, match="tensorboard package is not installed"):
            preflight(cfg.override({"run.tensorboard": True}), _info())
    with pytest.raises(ConfigError, match="unknown toy model preset"):
        preflight(cfg.override({"model.preset": "huge"}), _info())
    with pytest.raises(ck.CheckpointError, match="not found"):
        preflight(cfg.override({"run.resume": str(tmp_path / "nock")}), _info())
    assert not out.exists()
    # a checkpoint of the narrow toy net does not fit the wide one
    root = tmp_path / "other" / "checkpoints"
    from voxeltto.train.toy import ToyTask

    ck.save_checkpoint(root, 2, ck.trainable_state(ToyTask(8).trainable), {}, {"model": {"kind": "toy"}})
    with pytest.raises(ck.CheckpointError, match="does not fit the model"):
        preflight(cfg.override({"model.preset": "toy-wide", "run.resume": str(root)}), _info())
    assert not out.exists()


def test_registered_dataset_reader_feeds_training_clips(tmp_path):
    """A dataset reader from voxeltto.data (a tiny DL3DV-layout copy) mixed with procedural clips."""
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_dl3dv_copy
    from voxeltto.train.data import build_sources, clip_plan

    write_dl3dv_copy(procedural_views(1, 6, 28, 42), tmp_path / "dl3dv", downscale=2)
    cfg = TrainConfig.preset("toy").override({
        "data.datasets": [{"kind": "dl3dv", "path": str(tmp_path / "dl3dv"), "weight": 3.0},
                          {"kind": "toy"}],
        "data.min_frames": 2, "data.max_frames": 3, "data.height": 14, "data.width": 28})
    sources = build_sources(cfg.data)
    plan = clip_plan(cfg.data, 0) + clip_plan(cfg.data, 1) + clip_plan(cfg.data, 2)
    assert {r.source for r in plan} == {0, 1}  # both sources are drawn
    ref = next(r for r in plan if r.source == 0)
    v = sources[0].clip(ref.seed, ref.n_frames, 14, 28)
    assert (len(v), v.height, v.width) == (ref.n_frames, 14, 28)
    assert torch.equal(v.images, sources[0].clip(ref.seed, ref.n_frames, 14, 28).images)  # deterministic
    assert clip_plan(cfg.data, 5) == clip_plan(cfg.data, 5)
    assert clip_plan(cfg.data, 5) != clip_plan(cfg.data, 6)


def test_model_init_and_vfm_weights(tmp_path):
    """model.init loads head weights (shapes checked); VFM-mode weights load as model.vfm_weights."""
    from safetensors.torch import save_file

    from voxeltto.train.config import LossConfig, ModelSpec, VFMLossConfig
    from voxeltto.train.task import VoxelTTOTask
    from voxeltto.train.toy import ToyTask
    from voxeltto.train.vfm_pretrain import VFMTask

    src = ToyTask(8)
    with torch.no_grad():
        for p in src.trainable.parameters():
            p.add_(1.0)
    save_file(ck.trainable_state(src.trainable), str(tmp_path / "head.safetensors"))
    cfg = TrainConfig.preset("toy").override({"run.out_dir": str(tmp_path / "r"),
                                              "model.init": str(tmp_path / "head.safetensors")})
    prep = preflight(cfg, _info())
    for k, v in ck.trainable_state(prep.task.trainable).items():
        assert torch.equal(v, src.trainable.state_dict()[k])
    with pytest.raises(ck.CheckpointError, match="does not fit the model"):
        preflight(cfg.override({"model.preset": "toy-wide"}), _info())
    with pytest.raises(ConfigError, match="model.init: no weights file"):
        preflight(cfg.override({"model.init": str(tmp_path / "none.safetensors")}), _info())
    # the VFM mode's checkpoint weights are what head training loads as its frozen VFM
    torch.manual_seed(1)
    vfm = VFMTask.from_spec(ModelSpec(kind="vfm", preset="tiny"), VFMLossConfig())
    save_file(ck.trainable_state(vfm.trainable), str(tmp_path / "vfm.safetensors"))
    torch.manual_seed(2)
    task = VoxelTTOTask.from_spec(ModelSpec(kind="voxeltto", preset="tiny",
                                            vfm_weights=str(tmp_path / "vfm.safetensors")), LossConfig())
    sd = task.model.vfm.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in vfm.trainable.state_dict().items())
    assert not any(p.requires_grad for p in task.model.vfm.parameters())
    other = ck.trainable_state(VFMTask.from_spec(ModelSpec(kind="vfm", preset="da3-small"),
                                                 VFMLossConfig()).trainable)
    save_file({k: v for k, v in list(other.items())[:50]}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(ConfigError, match="does not fit VFM preset 'tiny'"):
        VoxelTTOTask.from_spec(ModelSpec(kind="voxeltto", preset="tiny",
                                         vfm_weights=str(tmp_path / "bad.safetensors")), LossConfig())


def test_resume_with_changed_config_warns(tmp_path):
    from voxeltto.train import train

    over = {"run.out_dir": str(tmp_path), "optim.steps": 2, "run.val_every": 0, "run.progress": False}
    train(TrainConfig.preset("toy").override(over))
    with pytest.warns(UserWarning, match=r"changed config \(loss.rgb\)"):
        preflight(TrainConfig.preset("toy").override({**over, "loss.rgb": 0.5}), _info())
