"""The windows of one reconstruction under torchrun: 2 gloo ranks on the CPU give what 1 process gives.

``voxeltto reconstruct --window 8 --overlap 2`` on 20 views plans 3 windows: round 1 runs windows 0
and 1 on ranks 0 and 1, round 2 window 2 on rank 0. Every rank places every window as one process
does (the same Sim(3) fits on the same depths), lifts its own into its accumulator, and rank 0 merges
the accumulators (float64 sums: only the summation order differs) and writes the scene. Unposed
(the Sim(3) chain crosses ranks) and posed (a TTO per window on the rank that runs it)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.pipeline import load_scene

N, WINDOW, OVERLAP = 20, 8, 2


@pytest.fixture(scope="module")
def scene_in(tmp_path_factory):
    from voxeltto.data.inputs import write_nerfstudio_scene

    d = tmp_path_factory.mktemp("win_dist")
    scene = make_scene(4242, "room")
    views = render_views(scene, make_trajectory(scene, N, "video", 28, 42, seed=4242))
    return d, write_nerfstudio_scene(views, d / "in", depth=False)


def _run(prefix, d, out, cams):
    argv = [*prefix, "-m", "voxeltto.cli.main", "reconstruct", "--images", str(d / "in" / "images"),
            "--window", str(WINDOW), "--overlap", str(OVERLAP), "--tto-steps", "2", "--renderer", "R",
            "--no-report", "--quiet", "--out", str(out)]
    if cams is not None:
        argv += ["--cameras", str(cams)]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONHASHSEED="0")
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


@pytest.mark.parametrize("posed", [False, True], ids=["unposed", "posed"])
def test_two_gloo_ranks_equal_one_process(scene_in, tmp_path, posed):
    d, tj = scene_in
    cams = tj if posed else None
    one = _run([sys.executable], d, tmp_path / "one", cams)
    two = _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"], d,
               tmp_path / "two", cams)
    sa, sb = (json.loads((o / "summary.json").read_text()) for o in (one, two))
    wa, wb = sa["windows"], sb["windows"]
    assert len(wa["windows"]) == len(wb["windows"]) == 3 and wb["ranks"] == 2 and "ranks" not in wa
    assert [w["views"] for w in wa["windows"]] == [w["views"] for w in wb["windows"]]
    assert [w["lifted"] for w in wa["windows"]] == [w["lifted"] for w in wb["windows"]] == [8, 6, 6]
    for x, y in zip(wa["windows"], wb["windows"], strict=True):
        for key in ("fit", "tto"):
            assert (key in x) == (key in y)
        if "fit" in x:  # the chain's fit of window 1 ran on rank 1's prediction, placed on every rank
            assert x["fit"]["scale"] == pytest.approx(y["fit"]["scale"], rel=1e-6)
        if "tto" in x:  # window 1's TTO ran on rank 1
            assert x["tto"]["loss"] == pytest.approx(y["tto"]["loss"], rel=1e-5)
    assert sa["counts"] == sb["counts"] and sa["counts"]["voxels"] > 100
    ga, ca, na = load_scene(one)
    gb, cb, nb = load_scene(two)
    assert na == nb and len(ga) == len(gb)
    for f in ("means", "scales", "quats", "opacities", "sh"):
        a, b = getattr(ga, f), getattr(gb, f)
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6, msg=f)
    torch.testing.assert_close(cb.w2c, ca.w2c, rtol=1e-5, atol=1e-6)
    for name in sorted(p.name for p in (one / "depth").glob("*.npy")):
        np.testing.assert_allclose(np.load(two / "depth" / name), np.load(one / "depth" / name),
                                   rtol=1e-5, atol=1e-6)
