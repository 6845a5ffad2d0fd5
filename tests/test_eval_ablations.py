"""Ablation runner: variants as training/model overrides, one training per distinct config, the real
trainer (1 step of the tiny head) and the evaluation protocol on a generated Replica copy."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from voxeltto.eval.ablations import (
    PAPER_VOXEL_SIZES,
    ablation_variants,
    backend_from_checkpoint,
    plan_trainings,
    run_ablation,
    train_config_for,
)
from voxeltto.eval.options import EvalOptions
from voxeltto.model import VoxelTTOConfig
from voxeltto.train import TrainConfig, latest_checkpoint


def _base() -> TrainConfig:
    return TrainConfig.preset("tiny-head").override(
        ["optim.steps=1", "optim.warmup_steps=0", "run.val_every=0", "run.ckpt_every=0", "run.progress=false"]
    )


def test_variants_and_plan(tmp_path):
    gpv = ablation_variants("gaussians_per_voxel")
    assert [v.model_overrides for v in gpv] == [[f"head.decoder.gaussians_per_voxel={n}"] for n in (1, 2, 4)]
    vs = ablation_variants("voxel_size")
    assert [float(v.model_overrides[0].split("=")[1]) for v in vs] == list(PAPER_VOXEL_SIZES)
    rd = ablation_variants("renderer")
    assert [(v.train_overrides, v.eval_renderer) for v in rd] == [
        (["loss.render_mode=V"], "V"),
        (["loss.render_mode=V"], "R"),
        (["loss.render_mode=R"], "V"),
        (["loss.render_mode=R"], "R"),
    ]
    plan = plan_trainings(rd)
    assert [[v.eval_renderer for v in g] for g in plan.values()] == [["V", "R"], ["V", "R"]]  # 2 trainings
    assert len(plan_trainings(gpv)) == 3 and len(plan_trainings(vs)) == 4
    dl = ablation_variants("depth_loss")
    assert [v.train_overrides for v in dl] == [[], ["loss.depth=0.0"]]
    with pytest.raises(ValueError, match="unknown ablation study"):
        ablation_variants("dropout")
    # overrides reach the training config and, through model.overrides, the model config
    cfg = train_config_for(_base(), rd[2], tmp_path / "t")
    assert cfg.loss.render_mode == "R" and cfg.run.out_dir == str(tmp_path / "t")
    cfg = train_config_for(_base(), dl[1], tmp_path / "t")
    assert cfg.loss.depth == 0.0 and cfg.loss.align == _base().loss.align
    cfg = train_config_for(_base(), vs[2], tmp_path / "t")
    m = VoxelTTOConfig.preset(cfg.model.preset).override(list(cfg.model.overrides))
    assert m.head.voxel.voxel_size == 0.003
    cfg = train_config_for(_base(), gpv[2], tmp_path / "t")
    assert VoxelTTOConfig.preset("tiny").override(cfg.model.overrides).head.decoder.gaussians_per_voxel == 4


def test_run_ablation_trains_and_evaluates(tmp_path):
    from safetensors.torch import load_file

    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_replica_copy

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        write_replica_copy(
            procedural_views(11, n_views=4, height=56, width=84, kind="room"), tmp_path / "replica", "room0"
        )
        opts = EvalOptions(
            dataset="replica",
            root=str(tmp_path / "replica"),
            settings="tto@1",
            n_context=3,
            n_test=1,
            lpips=False,
            figures=False,
            progress=False,
            renderer="R",
        )
        variants = ablation_variants("gaussians_per_voxel", gaussians_per_voxel=(1, 4))
        res = run_ablation(
            "gaussians_per_voxel", _base(), opts, tmp_path / "abl", variants=variants, progress=False
        )
        assert len(res["trainings"]) == 2
        counts = {}
        for key, t in res["trainings"].items():
            # the trainer ran with the variant's model overrides and wrote the head
            ck = latest_checkpoint(tmp_path / "abl" / "train" / key / "checkpoints")
            assert str(ck) == t["checkpoint"]
            meta = json.loads((ck / "meta.json").read_text())
            assert meta["step"] == 1
            assert any("gaussians_per_voxel" in o for o in t["model_overrides"])
            # the evaluated model carries exactly those trained head weights
            cfg = train_config_for(_base(), next(v for v in variants if v.name == t["variants"][0]), "x")
            be = backend_from_checkpoint(cfg, t["checkpoint"])
            w = load_file(f"{t['checkpoint']}/weights.safetensors")
            for k, v in be.model.head.state_dict().items():
                assert torch.equal(v, w[k]), k
            scene = json.loads((Path(res["evals"][t["variants"][0]]) / "scenes" / "room0.json").read_text())
            counts[t["variants"][0]] = scene["settings"][0]["counts"]["gaussians"]
        # same frozen VFM and TTO -> same voxels; the decoder splits each into 1 or 4 Gaussians
        assert counts["4 Gaussians/voxel"] == 4 * counts["1 Gaussian/voxel"] > 0
        with open(tmp_path / "abl" / "ablation.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert [(r["method"], r["protocol"]) for r in rows] == [
            ("1 Gaussian/voxel", "input"),
            ("1 Gaussian/voxel", "test"),
            ("4 Gaussians/voxel", "input"),
            ("4 Gaussians/voxel", "test"),
        ]
        assert all(float(r["psnr"]) > 0 and r["lpips"] == "" for r in rows)
        md = (tmp_path / "abl" / "ablation.md").read_text()
        assert "| 4 Gaussians/voxel | tto@1 |" in md and "LPIPS: unavailable" in md
    finally:
        torch.set_num_threads(n)


def test_cli_ablation_depth_loss(tmp_path, capsys):
    import yaml

    from voxeltto.cli.main import main
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_replica_copy

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        write_replica_copy(
            procedural_views(12, n_views=4, height=56, width=84, kind="room"), tmp_path / "replica", "room0"
        )
        rc = main(
            [
                "eval",
                "--dataset",
                "replica",
                "--root",
                str(tmp_path / "replica"),
                "--ablation",
                "depth_loss",
                "--train-config",
                "tiny-head",
                "--train-override",
                "optim.steps=1",
                "--train-override",
                "optim.warmup_steps=0",
                "--train-override",
                "run.val_every=0",
                "--train-override",
                "run.progress=false",
                "--settings",
                "tto@1",
                "--context-views",
                "3",
                "--test-views",
                "1",
                "--renderer",
                "R",
                "--no-lpips",
                "--no-figures",
                "--quiet",
                "--out",
                str(tmp_path / "abl"),
            ]
        )
    finally:
        torch.set_num_threads(n)
    assert rc == 0, capsys.readouterr().err
    assert "2 variants, 2 trainings" in capsys.readouterr().out
    res = json.loads((tmp_path / "abl" / "ablation.json").read_text())
    depth_w = {}
    for key, t in res["trainings"].items():
        cfg = yaml.safe_load((tmp_path / "abl" / "train" / key / "config.yaml").read_text())
        depth_w[t["variants"][0]] = cfg["loss"]["depth"]
        assert cfg["optim"]["steps"] == 1
    assert depth_w == {"full loss": TrainConfig.preset("tiny-head").loss.depth, "no depth loss": 0.0}
    assert depth_w["full loss"] > 0
    assert {r["method"] for r in res["rows"]} == {"full loss", "no depth loss"}
