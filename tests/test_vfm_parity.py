"""Bit-level parity of DA3Net with the official Depth Anything 3 code, on parity fixtures.

Every folder holding config.json + weights.safetensors + cases.npz under each path in
VOXELTTO_DA3_FIXTURES (colon-separated; default ../shared/fixtures/da3 beside the checkout) is a
fixture: the model is built from its config.json, loaded strictly, run on every case, and every
output array in cases.npz is compared at rtol 1e-4 / atol 1e-5.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from voxeltto.vfm import DA3Config, DA3Net
from voxeltto.vfm.checkpoint import load_state_dict_file

DEFAULT = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "da3"
INPUTS = {"images", "in_extrinsics", "in_intrinsics"}


def _roots() -> list[Path]:
    env = os.environ.get("VOXELTTO_DA3_FIXTURES")
    return [Path(p) for p in env.split(":") if p] if env else [DEFAULT]


def _fixtures() -> list[Path]:
    found = []
    for root in _roots():
        if not root.exists():
            continue
        for cfg in sorted(root.rglob("config.json")):
            d = cfg.parent
            if (d / "weights.safetensors").is_file() and (d / "cases.npz").is_file():
                found.append(d)
    return found


FIXTURES = _fixtures()

def _cases(d: Path) -> list[str]:
    with np.load(d / "cases.npz") as z:
        return sorted({k.split("/", 1)[0] for k in z.files})


PARAMS = [(d, c) for d in FIXTURES for c in _cases(d)]
_NETS: dict[Path, DA3Net] = {}


def _net(d: Path) -> DA3Net:
    if d not in _NETS:
        net = DA3Net(DA3Config.from_fixture(d / "config.json")).eval()
        report = load_state_dict_file(net, d / "weights.safetensors", strict=True)
        assert not report.missing and not report.unexpected
        _NETS[d] = net
    return _NETS[d]


def test_fixtures_found():
    assert FIXTURES, f"no DA3 parity fixture under {[str(r) for r in _roots()]} (set VOXELTTO_DA3_FIXTURES)"


def _strategy(d: Path, case: str) -> str:
    meta = d / "cases.json"
    if meta.is_file():
        info = json.loads(meta.read_text()).get(case, {})
        return info.get("strategy", "saddle_balanced")
    return "saddle_balanced"


@pytest.mark.parametrize("fixture,case", PARAMS, ids=[f"{d.name}-{c}" for d, c in PARAMS])
def test_parity(fixture: Path, case: str):
    net = _net(fixture)
    with np.load(fixture / "cases.npz") as z:
        arrays = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(case + "/")}
    images = torch.from_numpy(arrays["images"]).float()
    ext = torch.from_numpy(arrays["in_extrinsics"]).float() if "in_extrinsics" in arrays else None
    K = torch.from_numpy(arrays["in_intrinsics"]).float() if "in_intrinsics" in arrays else None
    with torch.no_grad():
        out = net(images, ext, K, ref_view_strategy=_strategy(fixture, case))
    got = {"depth": out.depth, "depth_conf": out.depth_conf, "extrinsics": out.extrinsics,
           "intrinsics": out.intrinsics, "pose_enc": out.pose_enc, "ray": out.ray, "ray_conf": out.ray_conf}
    for i, (patch, cam) in enumerate(out.feats):
        got[f"feat{i}_patch"] = patch
        got[f"feat{i}_cam"] = cam
    expected = {k: v for k, v in arrays.items() if k not in INPUTS}
    assert expected, f"case {case} holds no output arrays"
    unknown = sorted(set(expected) - set(got))
    assert not unknown, f"fixture arrays the model does not produce: {unknown}"
    for name, ref in expected.items():
        mine = got[name].detach().cpu().numpy()
        assert mine.shape == ref.shape, f"{case}/{name}: shape {mine.shape} != {ref.shape}"
        np.testing.assert_allclose(mine, ref, rtol=1e-4, atol=1e-5, err_msg=f"{fixture.name}/{case}/{name}")
