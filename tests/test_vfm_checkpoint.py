"""Checkpoint loading: hub prefix, hub folder layout, strict reports, dtype casts, clear errors."""

from __future__ import annotations

import json
import sys
import types

import pytest
import torch
from safetensors.torch import save_file

from test_vfm_units import random_net, tiny_cfg
from voxeltto.core.errors import WeightsError
from voxeltto.vfm import DA3Net
from voxeltto.vfm.checkpoint import load_da3, load_state_dict_file, resolve_checkpoint


def _sd(net, prefix="", dtype=None):
    return {prefix + k: (v.to(dtype) if dtype else v).contiguous() for k, v in net.state_dict().items()}


def _same(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_hub_prefix_and_fp16_cast(tmp_path):
    src = random_net(seed=1)
    path = tmp_path / "model.safetensors"
    save_file(_sd(src, "model."), str(path))
    dst = DA3Net(tiny_cfg())
    report = load_state_dict_file(dst, path, strict=True)
    assert report.ok and _same(src, dst)
    # float16 on disk (as the fixtures) -> float32 parameters
    save_file(_sd(src, dtype=torch.float16), str(tmp_path / "half.safetensors"))
    load_state_dict_file(dst, tmp_path / "half.safetensors")
    assert all(p.dtype == torch.float32 for p in dst.parameters())
    torch.testing.assert_close(dst.vit.pos_embed, src.vit.pos_embed, rtol=1e-3, atol=1e-3)


def test_hub_folder_layout(tmp_path):
    src = random_net(seed=2)
    save_file(_sd(src, "model."), str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps({k: v for k, v in tiny_cfg().to_dict().items()}))
    net = load_da3(tmp_path)
    assert _same(src, net) and not net.training
    assert not any(p.requires_grad for p in net.parameters())
    (tmp_path / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    _, cfg = resolve_checkpoint(tmp_path)
    assert cfg.embed_dim == 384 and cfg.depth == 12
    (tmp_path / "config.json").write_text(json.dumps({"model_name": "da3metric-large"}))
    with pytest.raises(WeightsError, match="any-view"):
        resolve_checkpoint(tmp_path)


def test_strict_report_names_keys(tmp_path):
    src = random_net(seed=3)
    sd = _sd(src)
    sd.pop("cam_dec.fc_t.bias")
    sd["head.extra.weight"] = torch.zeros(3)
    save_file(sd, str(tmp_path / "w.safetensors"))
    dst = DA3Net(tiny_cfg())
    with pytest.raises(WeightsError, match=r"1 missing key\(s\): cam_dec.fc_t.bias.*head.extra.weight"):
        load_state_dict_file(dst, tmp_path / "w.safetensors", strict=True)
    report = load_state_dict_file(dst, tmp_path / "w.safetensors", strict=False)
    assert report.missing == ["cam_dec.fc_t.bias"] and report.unexpected == ["head.extra.weight"]
    torch.testing.assert_close(dst.cam_dec.fc_t.weight, src.cam_dec.fc_t.weight)


def test_missing_checkpoint_says_what_to_download(tmp_path):
    hint = r"huggingface-cli download depth-anything/DA3-BASE --local-dir"
    with pytest.raises(WeightsError, match=hint):
        load_da3(tmp_path / "nowhere")
    with pytest.raises(WeightsError, match="no model.safetensors"):
        load_da3(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(WeightsError, match="safetensors"):
        load_da3(tmp_path, cfg=tiny_cfg())


def test_hub_id_offline_and_not_installed(monkeypatch):
    fake = types.ModuleType("huggingface_hub")

    def fail(*a, **k):
        raise OSError("offline")

    fake.hf_hub_download = fail
    monkeypatch.setitem(sys.modules, "huggingface_hub", fake)
    with pytest.raises(WeightsError, match="could not fetch depth-anything/DA3-SMALL.*offline"):
        load_da3("depth-anything/DA3-SMALL")
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)  # import fails
    with pytest.raises(WeightsError, match="huggingface_hub is not installed"):
        load_da3("depth-anything/DA3-SMALL")
