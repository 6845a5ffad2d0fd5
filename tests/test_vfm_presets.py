"""Presets build exactly the official DA3 state-dict keys and shapes (manifests of the real nets)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from voxeltto.core.config import ConfigError
from voxeltto.vfm import DA3Config, DA3Net
from voxeltto.vfm.lora import count_lora_params_for

MANIFESTS = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "da3" / "manifests"


@pytest.mark.parametrize("variant", ["da3-small", "da3-base", "da3-large", "da3-giant"])
def test_preset_matches_manifest(variant):
    manifest = json.loads((MANIFESTS / f"{variant}.keys.json").read_text())
    with torch.device("meta"):
        net = DA3Net(DA3Config.preset(variant))
    sd = {k: list(v.shape) for k, v in net.state_dict().items()}
    want = manifest["shapes"]
    assert sorted(set(want) - set(sd)) == []
    assert sorted(set(sd) - set(want)) == []
    assert {k: v for k, v in sd.items() if want[k] != v} == {}
    assert sum(p.numel() for p in net.parameters()) == manifest["param_count"]
    for mod, n in manifest["param_count_by_module"].items():
        assert sum(p.numel() for p in getattr(net, mod).parameters()) == n, mod


def test_presets_listed_and_schedule():
    assert {"da3-small", "da3-base", "da3-large", "da3-giant"} <= set(DA3Config.presets())
    g = DA3Config.preset("da3-giant")
    assert g.global_blocks == list(range(13, 40, 2))  # 14 global blocks, the first at 13
    assert DA3Config.preset("da3-large").global_blocks == list(range(9, 24, 2))


def test_from_fixture_and_bad_config(tmp_path):
    p = tmp_path / "config.json"
    p.write_text(json.dumps({"embed_dim": 64, "depth": 4, "num_heads": 2, "alt_start": 1, "qknorm_start": 1,
                             "rope_start": 1, "out_layers": [0, 1, 2, 3], "head_features": 8,
                             "head_out_channels": [4, 8, 16, 16], "cam_enc_heads": 2}))
    cfg = DA3Config.from_fixture(tmp_path)
    assert cfg.embed_dim == 64 and cfg.head_dim == 32
    p.write_text(json.dumps({"embed_dim": 64, "depht": 4}))
    with pytest.raises(ConfigError, match="depht"):
        DA3Config.from_fixture(p)
    with pytest.raises(ConfigError, match="divisible"):
        DA3Config(embed_dim=65, num_heads=2)


def test_lora_param_counts_per_preset():
    # r * C for A plus 3 * C * r for B_q, B_k, B_v on every block from alt_start (rank 8)
    names = [v for v in DA3Config.presets() if v.startswith("da3-")]
    counts = {v: count_lora_params_for(DA3Config.preset(v)) for v in names}
    assert counts["da3-small"] == 8 * 32 * 384
    assert counts["da3-base"] == 8 * 32 * 768
    assert counts["da3-large"] == 16 * 32 * 1024
    assert counts["da3-giant"] == 27 * 32 * 1536
    print("LoRA params (rank 8):", counts)
