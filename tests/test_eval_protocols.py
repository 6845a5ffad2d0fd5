"""Evaluation protocols without the learned model: frame selection, frames and scales checked on an
"oracle" backend whose Gaussians are the ground-truth depth lifted to 3D, tables and figures."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.geometry import Sim3, backproject_depth, quat_to_rotmat
from voxeltto.eval import tables
from voxeltto.eval.protocols import (
    DTU_CONTEXT_IDS,
    DTU_TEST_IDS,
    FRAME_SELECTION,
    FrameSelection,
    ProtocolConfig,
    Setting,
    evaluate_scene,
    frame_selection_for,
    parse_settings,
    select_frames,
)
from voxeltto.head.normalize import transform_gaussians
from voxeltto.pipeline import Prediction

C0 = 0.28209479177387814


# ------------------------------------------------------------------------------------------------
# frame selection
# ------------------------------------------------------------------------------------------------
def test_window_selection_is_seeded_and_interpolating():
    sel = FrameSelection("window", 8, 4, 60)
    a = select_frames(500, sel, dataset="replica", scene="room0", seed=0)
    b = select_frames(500, sel, dataset="replica", scene="room0", seed=0)
    assert a == b  # reproducible
    c = select_frames(500, sel, dataset="replica", scene="room0", seed=1)
    d = select_frames(500, sel, dataset="replica", scene="room1", seed=0)
    assert a != c and a != d  # the seed and the scene both enter
    assert len(a.context) == 8 and len(a.test) == 4
    assert a.context[-1] - a.context[0] == 60  # the whole window, first and last frame
    gaps = np.diff(a.context)
    assert gaps.max() - gaps.min() <= 1  # evenly spaced
    assert not set(a.context) & set(a.test)
    assert all(a.context[0] < t < a.context[-1] for t in a.test)  # interpolation only
    # a short scene: the window shrinks to the scene
    s = select_frames(5, FrameSelection("window", 3, 2, 60))
    assert s.context == [0, 2, 4] and len(s.test) == 2 and set(s.test) <= {1, 3}
    assert select_frames(3, FrameSelection("window", 3, 2, 60)).test == []  # nothing left to hold out


def test_fixed_selection_dtu_and_errors():
    sel = FRAME_SELECTION["dtu"]
    s = select_frames(49, sel, dataset="dtu", scene="scan24")
    assert s.context == sorted(DTU_CONTEXT_IDS[:3]) and s.test == sorted(DTU_TEST_IDS)
    with pytest.raises(ValueError, match="out of range"):
        select_frames(30, sel)
    with pytest.raises(ValueError, match="fewer than"):
        select_frames(2, FrameSelection("window", 3, 1, 10))
    with pytest.raises(ValueError, match="strategy"):
        FrameSelection("random")
    assert frame_selection_for("replica", n_context=3, n_test=None).n_context == 3
    assert frame_selection_for("replica").n_context == FRAME_SELECTION["replica"].n_context
    assert [s.tto_steps for s in parse_settings("no-tto,tto,tto@0", 7)] == [None, 7, 0]
    r = parse_settings("tto,refine@300", 7)[1]
    assert (r.name, r.tto_steps, r.refine_steps) == ("refine@300", 7, 300)
    for bad in ("refine@0", "refine@x"):
        with pytest.raises(ValueError, match="refine"):
            parse_settings(bad)
    with pytest.raises(ValueError, match="unknown setting"):
        parse_settings("foo")


def test_frame_selection_table_in_docs_matches_code():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "evaluation.md").read_text()
    for name, sel in FRAME_SELECTION.items():
        row = next((ln for ln in doc.splitlines() if ln.startswith(f"| {name} |")), None)
        assert row is not None, f"docs/evaluation.md has no row for {name}"
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1] == sel.strategy and int(cells[2]) == sel.n_context
        assert cells[3] == (str(sel.n_test) if sel.n_test > 0 else "all listed")
        if sel.strategy == "window":
            assert int(cells[4]) == sel.window


# ------------------------------------------------------------------------------------------------
# the oracle backend: Gaussians at the ground-truth depth of the context views
# ------------------------------------------------------------------------------------------------
def _oracle_gaussians(views, stride: int = 1) -> Gaussians:
    d = views.depths[:, ::stride, ::stride]
    pts = backproject_depth(views.depths.double(), views.cameras.K.double(), views.cameras.w2c.double())
    pts = pts[:, ::stride, ::stride]
    col = views.images.permute(0, 2, 3, 1)[:, ::stride, ::stride]
    valid = d > 0
    f = views.cameras.K[:, 0, 0].view(-1, 1, 1).expand_as(d)
    size = (d / f * 0.6 * stride)[valid]  # about a pixel footprint
    n = int(valid.sum())
    sh = ((col[valid] - 0.5) / C0)[:, None, :]
    return Gaussians(
        pts[valid].float(),
        torch.tensor([1.0, 0, 0, 0]).expand(n, 4).clone(),
        size[:, None].expand(n, 3).float().clone(),
        torch.full((n,), 0.99),
        sh.float(),
    )


class OracleBackend:
    """predict: the oracle scene in a known Sim(3) frame (as a feed-forward model in its own frame
    and scale); optimize: the oracle in the given cameras' frame (a perfect TTO)."""

    name = "oracle"
    device = "cpu"
    process_res = None  # the views are used at their size
    patch_size = None

    def __init__(self, context, frame: Sim3) -> None:
        self.ctx = context
        self.frame = frame  # ground truth world -> model frame
        self.g = _oracle_gaussians(context)

    def predict(self, images):
        f = self.frame
        g = transform_gaussians(self.g, Sim3(f.s.float(), f.R.float(), f.t.float()))
        c = self.ctx.cameras
        cams = Cameras(self.frame.apply_w2c(c.w2c.double()).float(), c.K, c.height, c.width)
        return Prediction(
            g, cams, self.ctx.depths * float(self.frame.s), torch.ones_like(self.ctx.depths), len(g)
        )

    def optimize(self, images, cameras, steps, *, progress=True):
        return Prediction(self.g, cameras, self.ctx.depths, torch.ones_like(self.ctx.depths), len(self.g)), [
            0.0
        ]


@pytest.fixture(scope="module")
def scene():
    from voxeltto.data import procedural_views

    v = procedural_views(5, n_views=4, height=42, width=56, kind="room")
    return v.select([0, 1, 3]), v.select([2])


def _frame() -> Sim3:
    q = torch.tensor([0.9, 0.2, -0.3, 0.25], dtype=torch.float64)
    R = quat_to_rotmat(q / q.norm())
    return Sim3(
        torch.tensor(2.5, dtype=torch.float64), R, torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    )


@pytest.mark.parametrize("renderer", ["R", "V"])
def test_oracle_frames_scales_and_metrics(scene, renderer):
    ctx, test = scene
    be = OracleBackend(ctx, _frame())
    cfg = ProtocolConfig(renderer=renderer, rmse_factor=100.0)
    no = evaluate_scene(be, ctx, test, Setting("no-tto"), cfg)
    tto = evaluate_scene(be, ctx, test, Setting("tto@3", 3), cfg)
    # the Umeyama alignment recovers the frame exactly: zero pose errors, scale 2.5 found
    assert no["pose"]["rot_err_deg"]["max"] < 1e-3 and no["pose"]["trans_err"]["max"] < 1e-5
    assert no["pose"]["align"] == "umeyama" and abs(no["pose"]["scale"] - 1 / 2.5) < 1e-6
    assert tto["pose"]["align"] == "first_camera" and tto["pose"]["rot_err_deg"]["max"] < 1e-3
    assert no["depth_scale"] == "umeyama" and tto["depth_scale"] == "none"
    assert (
        abs(no["input"]["depth_scale_factor"] - 1 / 2.5) < 1e-6 and tto["input"]["depth_scale_factor"] == 1.0
    )
    for proto in ("input", "test"):
        a, b = no[proto], tto[proto]
        # the same scene seen from the same cameras: the frame must not change any metric
        for k in ("psnr", "ssim", "rmse", "abs_rel", "delta_1.25", "coverage"):
            assert math.isfinite(a[k]) and abs(a[k] - b[k]) <= 2e-3 * max(1.0, abs(b[k])), (
                proto,
                k,
                a[k],
                b[k],
            )
        assert a["lpips"] is None and a["per_view"]["lpips"] == [None] * a["views"]
    # the input views are re-rendered from their own depth: near-exact RGB-D
    m = tto["input"]
    assert m["psnr"] > 20 and m["abs_rel"] < 0.04 and m["delta_1.25"] > 0.98 and m["coverage"] > 0.98, m
    # a test view between context views is mostly covered and its depth mostly right
    t = tto["test"]
    assert t["coverage"] > 0.9 and t["delta_1.25"] > 0.9 and t["psnr"] > 17, t
    assert t["per_view"]["name"] == list(test.names)


def test_oracle_median_policy_and_wrong_scale(scene):
    ctx, test = scene
    cfg = ProtocolConfig(renderer="R", depth_scale="median")
    be = OracleBackend(ctx, _frame())
    med = evaluate_scene(be, ctx, None, Setting("no-tto"), cfg)
    assert med["depth_scale"] == "median" and med["test"] is None
    assert med["input"]["abs_rel"] < 0.04
    assert (
        abs(med["input"]["depth_scale_factor"] - 1 / 2.5) < 0.02
    )  # median(gt)/median(pred) ~ the true scale

    # a "TTO" that returns the scene at twice the size but claims the given units: AbsRel sees it
    class Wrong(OracleBackend):
        def optimize(self, images, cameras, steps, *, progress=True):
            s = Sim3(torch.tensor(2.0), torch.eye(3), torch.zeros(3))
            return Prediction(
                transform_gaussians(self.g, s),
                cameras,
                self.ctx.depths,
                torch.ones_like(self.ctx.depths),
                len(self.g),
            ), []

    w = evaluate_scene(Wrong(ctx, _frame()), ctx, None, Setting("tto@1", 1), ProtocolConfig(renderer="R"))
    assert w["input"]["abs_rel"] > 0.3


# ------------------------------------------------------------------------------------------------
# tables and figures
# ------------------------------------------------------------------------------------------------
def _rows():
    base = {"method": "M", "setting": "no-tto", "protocol": "test", "depth_scale": "umeyama"}
    return [
        dict(
            base,
            scene="a",
            views=2,
            psnr=20.0,
            ssim=0.5,
            lpips=None,
            rmse=10.0,
            abs_rel=0.1,
            coverage=1.0,
            rot_err_deg_mean=1.0,
        ),
        dict(
            base,
            scene="b",
            views=3,
            psnr=30.0,
            ssim=0.7,
            lpips=None,
            rmse=float("nan"),
            abs_rel=0.3,
            coverage=0.5,
            rot_err_deg_mean=3.0,
        ),
    ]


def test_aggregate_csv_markdown_by_hand():
    agg = tables.aggregate_rows(_rows())
    assert len(agg) == 1
    r = agg[0]
    assert r["scenes"] == 2 and r["views"] == 5
    assert r["psnr"] == 25.0 and abs(r["ssim"] - 0.6) < 1e-12 and abs(r["abs_rel"] - 0.2) < 1e-12
    assert r["rmse"] == 10.0  # NaN scenes do not enter the mean
    assert r["lpips"] is None  # unavailable stays unavailable, never 0
    csv_text = tables.rows_to_csv(agg)
    header, line = csv_text.strip().splitlines()
    cells = dict(zip(header.split(","), line.split(","), strict=True))
    assert cells["lpips"] == "" and float(cells["psnr"]) == 25.0 and cells["delta_1.05"] == ""
    md = tables.markdown_tables(
        agg, title="t", depth_unit="cm", depth_scale_note="umeyama", lpips_note="weights not found"
    )
    row = next(ln for ln in md.splitlines() if ln.startswith("| M | no-tto |"))
    assert "| 25.00 | 0.6000 | n/a | 10.000 | 0.2000 |" in row
    assert "LPIPS: unavailable (weights not found)" in md and "RMSE (cm)" in md
    assert "Rot. err. mean" in md
    assert tables.to_jsonable({"x": float("inf"), "y": [float("nan"), 1.0]}) == {"x": None, "y": [None, 1.0]}


def test_figures_missing_matplotlib_message(monkeypatch, tmp_path):
    from voxeltto.eval import figures

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    with pytest.raises(figures.PlotDependencyMissing, match=r"voxeltto\[plots\].*--no-figures"):
        figures.plot_runtime({"a": {"x": 1.0}}, tmp_path / "r.png")
    assert not (tmp_path / "r.png").exists()


def test_lpips_unavailable_reason(monkeypatch, tmp_path):
    from voxeltto.eval.options import load_lpips

    monkeypatch.setenv("VOXELTTO_LPIPS_VGG", str(tmp_path / "nope.pth"))
    monkeypatch.setenv("VOXELTTO_LPIPS_LIN", str(tmp_path / "nope_lin.pth"))
    net, why = load_lpips(True, None)
    assert net is None and "LPIPS-VGG weights not found" in why and "nope.pth" in why
    assert load_lpips(False) == (None, "disabled with --no-lpips")


def test_two_context_views_use_first_camera_alignment(scene):
    ctx, test = scene
    two = ctx.select([0, 2])
    be = OracleBackend(two, _frame())
    cfg = ProtocolConfig(renderer="R")
    no = evaluate_scene(be, two, test, Setting("no-tto"), cfg)
    tto = evaluate_scene(be, two, test, Setting("tto@1", 1), cfg)
    assert no["pose"]["align"] == "first_camera" and no["pose"]["trans_err"]["max"] < 1e-5
    # first-camera alignment normalises scale by the mean camera distance: exact for a similarity
    assert abs(no["input"]["depth_scale_factor"] - 1 / 2.5) < 1e-5
    for k in ("psnr", "abs_rel", "coverage"):
        assert abs(no["test"][k] - tto["test"][k]) <= 2e-3 * max(1.0, abs(tto["test"][k])), k


def test_run_eval_without_depth(tmp_path):
    """A dataset without depth (DL3DV layout): RGB metrics only, depth columns absent, not 0."""
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_dl3dv_copy
    from voxeltto.eval.options import EvalOptions
    from voxeltto.eval.runner import run_eval

    write_dl3dv_copy(
        procedural_views(4, n_views=4, height=28, width=42, kind="room"), tmp_path / "dl3dv", "s1"
    )
    opts = EvalOptions(
        dataset="dl3dv",
        root=str(tmp_path / "dl3dv"),
        preset="tiny",
        weights="random",
        settings="no-tto",
        n_context=3,
        n_test=1,
        lpips=False,
        figures=False,
        progress=False,
        renderer="R",
    )
    summary = run_eval(opts, tmp_path / "out")
    assert summary["scenes"] == ["s1"] and summary["lpips"]["reason"] == "disabled with --no-lpips"
    agg = tables.load_aggregate(tmp_path / "out" / "aggregate.json")
    assert {r["protocol"] for r in agg} == {"input", "test"}
    for r in agg:
        assert math.isfinite(r["psnr"]) and r["abs_rel"] is None and r["rmse"] is None and r["lpips"] is None
    md = (tmp_path / "out" / "tables.md").read_text()
    head = next(ln for ln in md.splitlines() if ln.startswith("| Method |"))
    assert "PSNR" in head and "LPIPS" in head and "AbsRel" not in head
    assert "dl3dv has no ground-truth depth: RGB metrics only" in md
