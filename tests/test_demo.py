"""`voxeltto demo` end to end on a small procedural scene (the embedded default, reduced size)."""

from __future__ import annotations

import json

from voxeltto.cli.main import main


def test_demo_runs_and_the_geometry_oracle_renders_test_views(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--size", "42x56", "--tto-steps", "3", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "| run |" in printed and "geometry oracle" in printed
    summary = json.loads((out / "demo_summary.json").read_text())
    rows = {r["run"]: r for r in summary["rows"]}
    # the tiny preset refines the posed depth photometrically, so the demo also shows it without
    assert set(rows) == {"unposed", "posed + TTO", "posed + TTO, no depth refine", "geometry oracle"}
    # With the true depth and cameras the untrained voxel head's prior must reproduce the held-back
    # views far better than a flat image (about 10 dB here) and their depth closely.
    oracle = rows["geometry oracle"]
    assert oracle["test PSNR"] > 16.0
    assert oracle["test AbsRel"] < 0.15
    # its own input views: the prior's Gaussians are half a pixel footprint wide (the tiny preset's
    # footprint units), which softens single-pixel detail at this 42x56 (measured 23.9 dB; above 25 with
    # the old frame-unit voxels, 0.2 footprints wide, which left holes at 224 px instead)
    assert oracle["input PSNR"] > 22.0
    assert oracle["input PSNR"] > oracle["test PSNR"]
    # TTO ran against the given cameras and reports before/after errors
    posed = rows["posed + TTO"]
    assert posed["rot err before (deg)"] is not None and posed["rot err after (deg)"] is not None
    for run in ("unposed", "posed_TTO", "posed_TTO_no_refine", "geometry_oracle"):
        assert (out / run / "scene.ply").is_file() and (out / run / "report.html").is_file()
