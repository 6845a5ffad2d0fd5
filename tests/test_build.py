"""voxeltto.build: the one model builder and weights resolver (files, run folders, hub ids)."""

from __future__ import annotations

import sys
import types

import pytest
import torch
from safetensors.torch import save_file

from voxeltto.build import build_model, check_weights, resolve_weights
from voxeltto.core.errors import ConfigError, WeightsError


def _state(module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone().contiguous() for k, v in module.state_dict().items()}


@pytest.fixture(scope="module")
def random_tiny():
    model, untrained = build_model("tiny", "random")
    return model, untrained


def test_seeded_and_reports_untrained_parts(random_tiny):
    model, untrained = random_tiny
    assert untrained == ["VFM", "head"]
    again, _ = build_model("tiny", "random")
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in model.state_dict().items())
    other, _ = build_model("tiny", "random", seed=1)
    assert any(not torch.equal(v, other.state_dict()[k]) for k, v in model.state_dict().items())
    assert not model.training


def test_overrides_reach_the_config():
    model, _ = build_model("tiny", "random", overrides=["head.decoder.gaussians_per_voxel=1"])
    assert model.cfg.head.decoder.gaussians_per_voxel == 1


def test_bad_presets_are_config_errors():
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        build_model("nope", "random")


def test_whole_model_and_head_files(tmp_path, random_tiny):
    model, _ = random_tiny
    torch.manual_seed(5)
    with torch.no_grad():
        for p in model.head.parameters():
            p.add_(torch.randn_like(p))
    save_file({f"head.{k}": v for k, v in _state(model.head).items()} |
              {f"vfm.{k}": v for k, v in _state(model.vfm).items()}, str(tmp_path / "full.safetensors"))
    save_file(_state(model.head), str(tmp_path / "head.safetensors"))
    full, untrained = build_model("tiny", tmp_path / "full.safetensors")
    assert untrained == []
    assert all(torch.equal(v, full.head.state_dict()[k]) for k, v in model.head.state_dict().items())
    head, untrained = build_model("tiny", tmp_path / "head.safetensors")
    assert untrained == ["VFM"]
    assert all(torch.equal(v, head.head.state_dict()[k]) for k, v in model.head.state_dict().items())
    # a head with a missing key is refused, naming the key
    sd = _state(model.head)
    gone = sorted(sd)[0]
    del sd[gone]
    save_file(sd, str(tmp_path / "bad.safetensors"))
    with pytest.raises(WeightsError, match="1 missing key"):
        build_model("tiny", tmp_path / "bad.safetensors")


def test_run_folder_resolves_to_the_newest_checkpoint(tmp_path):
    run = tmp_path / "run" / "checkpoints"
    for step in (10, 200, 30):
        d = run / f"step_{step:08d}"
        d.mkdir(parents=True)
        for name in ("weights.safetensors", "state.pt", "meta.json"):
            (d / name).write_bytes(b"x")
    (run / "step_00000999").mkdir()  # incomplete: ignored
    assert resolve_weights(tmp_path / "run") == run / "step_00000200" / "weights.safetensors"
    assert resolve_weights(run) == run / "step_00000200" / "weights.safetensors"
    assert resolve_weights(run / "step_00000010") == run / "step_00000010" / "weights.safetensors"
    (run / "latest").write_text("step_00000030")
    assert resolve_weights(tmp_path / "run") == run / "step_00000030" / "weights.safetensors"


def test_da3_folder_and_missing_paths(tmp_path):
    (tmp_path / "da3").mkdir()
    (tmp_path / "da3" / "model.safetensors").write_bytes(b"x")
    assert resolve_weights(tmp_path / "da3") == tmp_path / "da3" / "model.safetensors"
    with pytest.raises(WeightsError, match="holds no model.safetensors"):
        resolve_weights(tmp_path)
    with pytest.raises(WeightsError, match="weights not found"):
        resolve_weights(tmp_path / "nothing.safetensors")
    with pytest.raises(WeightsError, match="weights not found"):
        check_weights(str(tmp_path / "nothing"), "tiny")
    check_weights("hf:depth-anything/DA3-BASE", "da3-base")  # a hub id passes the early check offline


def test_hub_id_without_huggingface_hub_names_the_download(monkeypatch):
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)  # import fails
    with pytest.raises(WeightsError, match="huggingface_hub is not installed.*huggingface-cli download"):
        resolve_weights("hf:depth-anything/DA3-BASE")


def test_hub_id_offline_names_the_download(monkeypatch):
    calls = []

    def offline(repo, filename, cache_dir=None):
        calls.append((repo, filename))
        raise OSError("no network (simulated)")

    monkeypatch.setitem(sys.modules, "huggingface_hub", types.SimpleNamespace(hf_hub_download=offline))
    with pytest.raises(WeightsError, match="could not fetch depth-anything/DA3-BASE.*huggingface-cli"):
        resolve_weights("hf:depth-anything/DA3-BASE")
    assert calls == [("depth-anything/DA3-BASE", "model.safetensors")]


def test_hub_id_fetched(monkeypatch, tmp_path):
    (tmp_path / "model.safetensors").write_bytes(b"x")
    (tmp_path / "config.json").write_text('{"model_name": "da3-base"}')

    def fetch(repo, filename, cache_dir=None):
        assert repo == "depth-anything/DA3-BASE"
        return str(tmp_path / filename)

    monkeypatch.setitem(sys.modules, "huggingface_hub", types.SimpleNamespace(hf_hub_download=fetch))
    assert resolve_weights("hf:depth-anything/DA3-BASE") == tmp_path / "model.safetensors"
    assert resolve_weights("depth-anything/DA3-BASE") == tmp_path / "model.safetensors"  # the bare id too
