"""`voxeltto eval --paper-tables`: the paper's Tables 1-5 from real runs on generated dataset copies
(Replica and T&T under --protocol paper, DTU with its Chamfer data, a depth-loss ablation), our rows
beside the paper's, units as the paper prints them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from test_eval_dtu import idr, world  # noqa: F401  (the DTU copy, its evaluation data and run)
from voxeltto.cli.main import main
from voxeltto.eval.options import EvalOptions
from voxeltto.eval.paper_tables import PAPER_ROWS, load_runs, paper_tables_markdown
from voxeltto.eval.runner import run_eval

H, W = 28, 42


def _opts(dataset, root, **kw):
    base = dict(dataset=dataset, root=str(root), preset="tiny", weights="random", settings="no-tto,tto",
                tto_steps=1, n_context=3, n_test=1, lpips=False, figures=False, progress=False, renderer="R",
                protocol="paper", process_res=42)
    return EvalOptions(**{**base, **kw})


@pytest.fixture(scope="module")
def runs(tmp_path_factory, idr):  # noqa: F811
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_replica_copy, write_tanks_temples_copy
    from voxeltto.eval.ablations import ablation_variants, run_ablation
    from voxeltto.train import TrainConfig

    tmp = tmp_path_factory.mktemp("tables")
    write_replica_copy(procedural_views(21, n_views=4, height=H, width=W, kind="room"), tmp / "replica",
                       "room0")
    write_tanks_temples_copy(procedural_views(22, n_views=4, height=H, width=W, kind="outdoor"), tmp / "tnt",
                             "truck")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with pytest.warns(Warning):  # random weights
            run_eval(_opts("replica", tmp / "replica"), tmp / "eval_replica")
        with pytest.warns(Warning):
            run_eval(_opts("tanks_temples", tmp / "tnt"), tmp / "eval_tnt")
        base = TrainConfig.preset("tiny-head").override(
            ["optim.steps=1", "optim.warmup_steps=0", "run.val_every=0", "run.ckpt_every=0",
             "run.progress=false"])
        opts = _opts("replica", tmp / "replica", settings="tto@1", protocol="default", weights=None,
                     process_res=None)
        run_ablation("depth_loss", base, opts, tmp / "abl", variants=ablation_variants("depth_loss"),
                     progress=False)
    finally:
        torch.set_num_threads(n)
    return [tmp / "eval_replica", tmp / "eval_tnt", idr[0].parent / "out_idr", tmp / "abl"]


def _table(md: str, n: int) -> str:
    return md.split(f"## Table {n}:")[1].split("\n## ")[0]


def test_tables_hold_our_rows_and_the_papers(runs, tmp_path, capsys):
    folders = runs
    assert main(["eval", "--paper-tables", *map(str, folders), "--out", str(tmp_path / "tables")]) == 0, \
        capsys.readouterr().err
    md = (tmp_path / "tables" / "paper_tables.md").read_text()
    data = json.loads((tmp_path / "tables" / "paper_tables.json").read_text())
    assert [r["dataset"] for r in data["runs"]] == ["replica", "tanks_temples", "dtu"]
    agg = {r["dataset"]: json.loads((Path(r["path"]) / "aggregate.json").read_text())["rows"]
           for r in data["runs"]}
    # Table 1: our w/o TTO row carries the run's PSNR / SSIM for both datasets, the paper's rows after
    t1 = _table(md, 1)
    rep = next(r for r in agg["replica"] if r["setting"] == "w/o TTO" and r["protocol"] == "test")
    line = next(x for x in t1.splitlines() if x.startswith(f"| {rep['method']}: w/o TTO |"))
    cells = [c.strip() for c in line.strip("|").split("|")][1:]
    assert len(cells) == 12 and cells[3] == f"{rep['psnr']:.2f}" and cells[4] == f"{rep['ssim']:.3f}"
    assert cells[5] == "n/a" and cells[6] != "n/a"  # LPIPS off in the run: n/a, never 0; TAT filled
    assert "| paper: Ours | 29.91 | 0.896 | 0.170 | 28.54 | 0.876 | 0.172 | 20.89 |" in t1
    # Table 2: Rel and the deltas in percent, as the paper prints them
    t2 = _table(md, 2)
    line = next(x for x in t2.split("*TAT*")[0].splitlines() if x.startswith(f"| {rep['method']}: w/o TTO |"))
    cells = [c.strip() for c in line.strip("|").split("|")][1:]
    assert cells[6] == f"{100 * rep['abs_rel']:.3f}" and cells[9] == f"{100 * rep['delta_1.25']:.2f}"
    assert "| paper: Ours | 6.167 | 0.688 | 98.66 |" in t2 and "*TAT*" in t2 and "RMSE in cm" in t2
    # Table 3: pose rows with the mean rotation error, and the paper's
    t3 = _table(md, 3)
    assert re.search(r"\| .*: w/o TTO \| \d+\.\d{3} \|", t3) and "| paper: Ours | 0.220 | 0.316 |" in t3
    # Table 4: the DTU run's Chamfer numbers, and the paper's three rows
    t4 = _table(md, 4)
    dtu = next(r for r in agg["dtu"] if r.get("chamfer_overall") is not None and r["protocol"] == "input")
    assert f"{dtu['chamfer_overall']:.3f}" in t4 and "| paper: VoxelTTO | 2.952 | 3.880 | 3.416 |" in t4
    # Table 5: both depth-loss variants, then the paper's rows of that group
    t5 = _table(md, 5)
    assert "| Depth Loss | full loss |" in t5 and "| Depth Loss | no depth loss |" in t5
    assert "| Depth Loss | paper: No L_depth | 28.25 |" in t5
    assert t5.count("paper:") == len(PAPER_ROWS["table5"])
    for n in range(1, 6):  # what made our rows, under every table
        assert "Our rows:" in _table(md, n)
    assert "protocol paper" in t1 and "weights random" in t1


def test_bad_folders_are_refused_before_writing(tmp_path, capsys):
    bad = tmp_path / "nothing"
    bad.mkdir()
    assert main(["eval", "--paper-tables", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "neither a voxeltto eval folder" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    with pytest.raises(Exception, match="no runs"):
        load_runs([])
    assert "n/a" in paper_tables_markdown([], [])  # no run: every cell of ours is n/a, the paper's stay
