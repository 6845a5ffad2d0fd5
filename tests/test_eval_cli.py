"""``voxeltto eval`` end to end on a generated dataset copy: procedural scenes written in the Replica
(NICE-SLAM) layout, the tiny model with random weights, LPIPS with generated weights, the TTO
sweep and the runtime chart. Quality is meaningless here; checked are the files, finiteness, and
that JSON, CSV and Markdown tell the same numbers (and that aggregates are the scene means)."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch

from voxeltto.cli.main import main
from voxeltto.eval.protocols import frame_selection_for, select_frames
from voxeltto.eval.tables import MD_DECIMALS, METRICS

SCENES = ("room0", "room1")
N_FRAMES, H, W = 4, 56, 84


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_replica_copy
    from voxeltto.metrics.lpips import LPIPSVGG

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("eval")
    for i, s in enumerate(SCENES):
        write_replica_copy(
            procedural_views(11 + i, n_views=N_FRAMES, height=H, width=W, kind="room"), root / "replica", s
        )
    # too short for 3 context views: skipped with the reason, the others go on
    write_replica_copy(
        procedural_views(13, n_views=2, height=H, width=W, kind="room"), root / "replica", "room2"
    )
    torch.manual_seed(0)
    net = LPIPSVGG()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.05)
        for lin in net.lins:
            lin.weight.abs_()  # LPIPS heads are non-negative
    net.save_safetensors(root / "lpips.safetensors")
    out = root / "out"
    try:
        rc = main(
            [
                "eval",
                "--dataset",
                "replica",
                "--root",
                str(root / "replica"),
                "--preset",
                "tiny",
                "--weights",
                "random",
                "--context-views",
                "3",
                "--test-views",
                "1",
                "--tto-steps",
                "2",
                "--sweep",
                "0,2",
                "--renderer",
                "R",
                "--lpips-weights",
                str(root / "lpips.safetensors"),
                "--quiet",
                "--out",
                str(out),
            ]
        )
    finally:
        torch.set_num_threads(n)
    assert rc == 0
    return out


def _md_tables(text: str) -> dict[str, list[dict[str, str]]]:
    """{section title: rows as {header: cell}} of every Markdown table (parsed independently)."""
    out, title, header = {}, None, None
    for ln in text.splitlines():
        if ln.startswith("## "):
            title, header = ln[3:].strip(), None
        elif ln.startswith("|") and title is not None:
            cells = [c.strip() for c in ln.strip().strip("|").split("|")]
            if header is None:
                header = cells
                out[title] = []
            elif not set(ln) <= set("|-: "):
                out[title].append(dict(zip(header, cells, strict=True)))
        else:
            header = None if not ln.startswith("|") else header
    return out


def _header(key: str) -> str:
    m = next(m for m in METRICS if m.key == key)
    h = f"{m.header} (cm)" if key == "rmse" else m.header
    return f"{h} {'↑' if m.higher_is_better else '↓'}"


def test_files_exist(evaluated):
    out = evaluated
    for f in [
        "eval.json",
        "aggregate.json",
        "aggregate.csv",
        "per_scene.csv",
        "tables.md",
        "runtime.json",
        "sweep.json",
        "sweep.csv",
        "figures/runtime.png",
        "figures/tto_sweep.png",
    ] + [f"scenes/{s}.json" for s in SCENES]:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    for png in ("figures/runtime.png", "figures/tto_sweep.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        from PIL import Image

        w, h = Image.open(out / png).size
        assert w > 200 and h > 100
    summary = json.loads((out / "eval.json").read_text())
    assert summary["lpips"]["available"] and summary["scenes"] == list(SCENES)
    assert (
        list(summary["skipped"]) == ["room2"]
        and "fewer than the 3 context views" in summary["skipped"]["room2"]
    )
    assert not (out / "scenes" / "room2.json").exists()
    assert [s["name"] for s in summary["settings"]] == ["no-tto", "tto@2"]


def test_split_is_the_documented_selection(evaluated):
    sel = frame_selection_for("replica", n_context=3, n_test=1)
    for s in SCENES:
        rec = json.loads((evaluated / "scenes" / f"{s}.json").read_text())["split"]
        split = select_frames(N_FRAMES, sel, dataset="replica", scene=s, seed=0)
        assert rec["context"] == split.context and rec["test"] == split.test
        assert rec["context_names"] == [f"frame{i:06d}" for i in split.context]
        assert rec["size"] == [H, W] and len(rec["test"]) == 1


def test_numbers_finite_and_consistent(evaluated):
    out = evaluated
    per_scene = {s: json.loads((out / "scenes" / f"{s}.json").read_text()) for s in SCENES}
    agg = json.loads((out / "aggregate.json").read_text())["rows"]
    assert {(r["setting"], r["protocol"]) for r in agg} == {
        (a, b) for a in ("no-tto", "tto@2") for b in ("input", "test")
    }
    keys = [m.key for m in METRICS]
    for r in agg:
        # aggregate = mean over scenes of the per-scene JSON (recomputed here)
        for k in keys:
            vals = []
            for s in SCENES:
                st = next(x for x in per_scene[s]["settings"] if x["setting"] == r["setting"])
                v = st[r["protocol"]][k]
                assert v is not None and math.isfinite(v), (s, r["setting"], k, v)
                # the per-view lists average to the view mean
                pv = st[r["protocol"]]["per_view"][k]
                assert abs(sum(pv) / len(pv) - v) < 1e-9
                vals.append(v)
            assert r[k] is not None and abs(r[k] - sum(vals) / len(vals)) < 1e-12, (k, r[k], vals)
        assert r["scenes"] == 2 and r["depth_scale"] == ("umeyama" if r["setting"] == "no-tto" else "none")
        assert 0 <= r["ssim"] <= 1 and r["lpips"] >= 0 and r["rmse"] >= 0 and 0 <= r["coverage"] <= 1
    # CSV holds the JSON numbers exactly
    with open(out / "aggregate.csv", newline="") as f:
        csv_rows = list(csv.DictReader(f))
    assert len(csv_rows) == len(agg)
    for r, c in zip(agg, csv_rows, strict=True):
        assert (c["setting"], c["protocol"]) == (r["setting"], r["protocol"])
        for k in keys + ["rot_err_deg_mean", "trans_err_mean"]:
            assert float(c[k]) == r[k], k
    with open(out / "per_scene.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 2 * 2 * len(SCENES)
    # Markdown shows them rounded to the stated decimals
    md = _md_tables((out / "tables.md").read_text())
    titles = {"input": "Input views (context re-rendered)", "test": "Test views (novel-view synthesis)"}
    for r in agg:
        row = next(x for x in md[titles[r["protocol"]]] if x["Setting"] == r["setting"])
        for k in keys:
            assert row[_header(k)] == f"{r[k]:.{MD_DECIMALS[k]}f}", (k, row[_header(k)], r[k])
    pose = {x["Setting"]: x for x in md["Context camera poses"]}
    for r in agg:
        assert pose[r["setting"]]["Rot. err. mean (°) ↓"] == f"{r['rot_err_deg_mean']:.3f}"
    text = (out / "tables.md").read_text()
    assert "Depth scale policy" in text and "Umeyama" in text and "LPIPS: VGG" in text


def test_sweep_and_runtime(evaluated):
    out = evaluated
    sw = json.loads((out / "sweep.json").read_text())
    assert sw["iterations"] == [0, 2] and sw["protocol"] == "test" and sw["lpips_unavailable"] is None
    for k in ("lpips", "abs_rel", "psnr"):
        assert len(sw[k]) == 2 and all(v is not None and math.isfinite(v) for v in sw[k])
        for j in range(2):  # the mean of the per-scene values
            assert abs(sw[k][j] - sum(sw["per_scene"][s][k][j] for s in SCENES) / len(SCENES)) < 1e-12
    # 2 TTO iterations in the sweep = the tto@2 setting of the main run (same seeded TTO)
    agg = json.loads((out / "aggregate.json").read_text())["rows"]
    tto_test = next(r for r in agg if r["setting"] == "tto@2" and r["protocol"] == "test")
    assert (
        abs(sw["abs_rel"][1] - tto_test["abs_rel"]) < 1e-6 and abs(sw["lpips"][1] - tto_test["lpips"]) < 1e-6
    )
    with open(out / "sweep.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iterations"]) for r in rows] == [0, 2] and float(rows[1]["lpips"]) == sw["lpips"][1]
    rt = json.loads((out / "runtime.json").read_text())["seconds_per_scene"]
    assert set(rt) == {"no-tto", "tto@2"}
    for name, mods in rt.items():
        assert all(math.isfinite(v) and v >= 0 for v in mods.values())
        for m in ("VFM ViT blocks", "feature DPT", "sparse U-Net", "decoder", "lift + voxelize", "render"):
            assert mods[m] > 0, (name, m)
    assert rt["tto@2"]["TTO (LoRA steps, alignment)"] > 0


def test_eval_errors(tmp_path, capsys):
    rc = main(
        [
            "eval",
            "--dataset",
            "replica",
            "--root",
            str(tmp_path / "missing"),
            "--weights",
            "random",
            "--preset",
            "tiny",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2 and "is not a folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    rc = main(
        [
            "eval",
            "--dataset",
            "replica",
            "--root",
            str(tmp_path / "empty"),
            "--weights",
            "random",
            "--preset",
            "tiny",
            "--settings",
            "bogus",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2 and "unknown setting" in capsys.readouterr().err
    rc = main(
        [
            "eval",
            "--dataset",
            "replica",
            "--root",
            str(tmp_path / "empty"),
            "--preset",
            "nope",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2 and "unknown preset" in capsys.readouterr().err


def test_combine_runs(evaluated, tmp_path, capsys):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(evaluated, other)
    data = json.loads((other / "aggregate.json").read_text())
    for r in data["rows"]:  # pretend a second method: same layout, other numbers
        r["method"] = "Baseline"
        r["psnr"] = r["psnr"] + 1.0
    (other / "aggregate.json").write_text(json.dumps(data))
    rc = main(["eval", "--combine", str(evaluated), str(other), "--out", str(tmp_path / "cmp")])
    assert rc == 0, capsys.readouterr().err
    md = _md_tables((tmp_path / "cmp" / "combined.md").read_text())
    rows = md["Test views (novel-view synthesis)"]
    assert [(r["Method"], r["Setting"]) for r in rows] == [
        ("VoxelTTO", "no-tto"),
        ("VoxelTTO", "tto@2"),
        ("Baseline", "no-tto"),
        ("Baseline", "tto@2"),
    ]
    ours = json.loads((evaluated / "aggregate.json").read_text())["rows"]
    t = next(r for r in ours if r["setting"] == "tto@2" and r["protocol"] == "test")
    assert (
        rows[3][_header("psnr")] == f"{t['psnr'] + 1.0:.2f}"
        and rows[1][_header("psnr")] == f"{t['psnr']:.2f}"
    )
    with open(tmp_path / "cmp" / "combined.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 8
    rc = main(["eval", "--combine", str(evaluated), str(evaluated), "--out", str(tmp_path / "dup")])
    assert rc == 2 and "same method and setting" in capsys.readouterr().err
    rc = main(["eval", "--out", str(tmp_path / "x")])
    assert rc == 2 and "--dataset and --root are required" in capsys.readouterr().err
