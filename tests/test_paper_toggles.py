"""scripts/paper_toggles.py's core on one tiny scene with two toggles: the rows, finite numbers, the
Markdown table, and the seed check against the tiny weights' training clips."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "paper_toggles.py"


@pytest.fixture(scope="module")
def pt(load_script):
    return load_script("paper_toggles")


def test_rows_are_planned_from_the_preset(pt):
    from voxeltto.model import VoxelTTOConfig
    from voxeltto.tto.config import PAPER_CHOICES

    tto = VoxelTTOConfig.preset("tiny").tto
    rows = {r.name: r for r in pt.plan_rows(tto, ["lift", "free_space", "lora_init"], from_paper=True)}
    assert rows["paper"].fields == PAPER_CHOICES and rows["default"].fields == {}
    assert rows["default -lift"].fields == {"lift_cameras": "predicted"}
    assert rows["default +free_space"].fields == {"free_space": True}  # off by default: flipped on
    assert rows["default -lora_init"].fields == {"lora_init": "random", "train_A": True}
    assert rows["paper +lift"].fields["lift_cameras"] == "given"
    assert "paper +free_space" not in rows  # not a from-paper toggle
    assert set(pt.DEFAULT_TOGGLES) >= {"lift", "scale_fit", "per_view_scale", "depth_refine", "free_space",
                                       "keep_best", "rot_loss", "lora_init", "trans_target", "intrinsics",
                                       "lora_layers"}


def test_seeds_are_disjoint_from_training(pt):
    from voxeltto.train.config import TrainConfig
    from voxeltto.train.data import clip_plan

    seeds = list(range(pt.FIRST_SEED, pt.FIRST_SEED + 30))
    assert pt.training_seed_collisions(seeds) == []
    root = SCRIPT.parents[1] / "configs"
    used = clip_plan(TrainConfig.load(root / "tiny-vfm-rooms.yaml").data.replace(seed=2), 7)[0].seed
    assert pt.training_seed_collisions([used, pt.FIRST_SEED]) == [used]


def test_core_on_one_scene_two_toggles(pt):
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cases = pt.make_cases([pt.FIRST_SEED], ["room"])
        from voxeltto.model import VoxelTTOConfig

        rows = pt.plan_rows(VoxelTTOConfig.preset("tiny").tto, ["keep_best", "rot_loss"], from_paper=False)
        res = pt.measure(rows, cases, steps=2)
    finally:
        torch.set_num_threads(n)
    names = [r["name"] for r in res["rows"]]
    assert names == ["default", "paper", "default -keep_best", "default -rot_loss"]
    for r in res["rows"]:
        assert r["errors"] == 0, r["per_scene"]
        for k in ("rot", "trans", "psnr", "abs_rel", "rot_before"):
            for part in ("all", "room"):
                assert math.isfinite(r["means"][part][k]), (r["name"], part, k)
    # each row ran the config it names (the override reached the model)
    cfgs = {r["name"]: r["tto_config"] for r in res["rows"]}
    assert cfgs["default -keep_best"]["keep_best"] is False and cfgs["default"]["keep_best"] is True
    assert cfgs["default -rot_loss"]["rot_loss"] == "chordal" and cfgs["paper"]["lift_cameras"] == "predicted"
    md = pt.markdown(res, "python scripts/paper_toggles.py --scenes 1")
    for name in names:
        assert f"| {name} |" in md
    assert "n/a" not in md.split("\n\n")[0] and "Command: `python scripts/paper_toggles.py" in md
