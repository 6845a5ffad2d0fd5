"""``voxeltto eval --protocol paper``: the paper's TTO route on the built model, one first-camera
alignment for every pose row, "w/o TTO" = the frozen VFM's prediction (never 0 TTO steps, also in the
sweep), 518 px, the paper's depth-loss ablation and the Tanks and Temples depth note. Tiny random
model on procedural scenes: the numbers are meaningless, the plumbing is checked."""

from __future__ import annotations

import json

import pytest
import torch

from voxeltto.eval.ablations import ablation_variants
from voxeltto.eval.options import EvalOptions, effective_process_res
from voxeltto.eval.protocols import (
    PAPER_PROCESS_RES,
    PROTOCOLS,
    WITHOUT_TTO,
    ProtocolConfig,
    Setting,
    paper_overrides,
    parse_settings,
)
from voxeltto.eval.runner import _prepare, run_eval
from voxeltto.eval.sweep import tto_sweep
from voxeltto.tto.config import PAPER_CHOICES, TTOConfig

H, W = 28, 42


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def replica_root(tmp_path_factory):
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_replica_copy

    root = tmp_path_factory.mktemp("paper") / "replica"
    write_replica_copy(procedural_views(21, n_views=4, height=H, width=W, kind="room"), root, "room0")
    return root


def _opts(root, **kw) -> EvalOptions:
    base = dict(dataset="replica", root=str(root), preset="tiny", weights="random", settings="no-tto,tto",
                tto_steps=1, n_context=3, n_test=1, lpips=False, figures=False, progress=False, renderer="R")
    return EvalOptions(**{**base, **kw})


def test_protocol_choices_and_overrides():
    assert PROTOCOLS == ("default", "paper")
    ov = paper_overrides()
    assert len(ov) == len(PAPER_CHOICES) and all(o.startswith("tto.") for o in ov)
    assert TTOConfig().override([o[4:] for o in ov]) == TTOConfig.preset("paper")


def test_paper_protocol_builds_the_paper_tto_config(replica_root):
    with pytest.warns(Warning):
        run = _prepare(_opts(replica_root, protocol="paper"), None)
    cfg = run.backend.model.cfg
    assert {k: getattr(cfg.tto, k) for k in PAPER_CHOICES} == PAPER_CHOICES
    assert {k: getattr(run.backend.tto, k) for k in PAPER_CHOICES} == PAPER_CHOICES  # what optimize runs
    assert cfg.tto.lift_cameras == "predicted" and cfg.tto.scale_fit == "none"
    # the paper's size: the model and the backend run at 518
    assert cfg.process_res == PAPER_PROCESS_RES == 518 and run.backend.process_res == 518
    assert run.cfg.no_tto_align == "umeyama"  # the w/o TTO rows: Umeyama on the centres, as stated
    # the default protocol keeps the preset's route (the tiny preset differs from the paper's)
    with pytest.warns(Warning):
        base = _prepare(_opts(replica_root), None)
    assert base.backend.model.cfg.tto.lift_cameras == "given" and base.backend.model.cfg.process_res == 112
    assert base.cfg.no_tto_align == "umeyama_axes"  # pose-aware (docs/evaluation.md)
    # a user override still wins, and the result says so through eval.json's model_overrides
    opts = _opts(replica_root, protocol="paper", model_overrides=["tto.keep_best=true"], process_res=56)
    with pytest.warns(Warning):
        run2 = _prepare(opts, None)
    assert run2.backend.model.cfg.tto.keep_best is True and run2.backend.process_res == 56
    assert effective_process_res(opts) == 56


def test_paper_protocol_refuses_a_backend_off_the_paper_route(replica_root):
    from voxeltto.core.errors import ConfigError
    from voxeltto.pipeline import load_backend

    with pytest.warns(Warning):
        be = load_backend("tiny", "random", "cpu")
    with pytest.raises(ConfigError, match="lift_cameras"):
        _prepare(_opts(replica_root, protocol="paper"), be)
    with pytest.warns(Warning):  # the reconstruct route's paper backend is on the paper's route
        _prepare(_opts(replica_root, protocol="paper"), load_backend("tiny", "random", "cpu", route="paper"))


def test_settings_under_paper_name_the_frozen_prediction():
    default = parse_settings("no-tto,tto", 20)
    paper = parse_settings("no-tto,tto", 20, "paper")
    assert [s.name for s in default] == ["no-tto", "tto@20"]
    assert [s.name for s in paper] == [WITHOUT_TTO, "tto@20"]
    assert paper[0].tto_steps is None and not paper[0].uses_tto  # not "0 TTO steps"


@pytest.fixture(scope="module")
def paper_run(replica_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("paper_out")
    with pytest.warns(Warning):
        paper = run_eval(_opts(replica_root, protocol="paper", sweep=[0, 1]), out / "paper")
    with pytest.warns(Warning):
        default = run_eval(_opts(replica_root), out / "default")
    return out, paper, default


def test_the_papers_alignment_per_row_under_paper(paper_run):
    """w/o TTO: Umeyama Sim(3) on the camera centres (§ Preliminaries and Challenges); TTO rows: the
    first-camera frame of the TTO loss (§ Test-Time Optimization for VFMs)."""
    out, paper, default = paper_run
    scene = json.loads((out / "paper" / "scenes" / "room0.json").read_text())
    rows = {s["setting"]: s for s in scene["settings"]}
    assert set(rows) == {WITHOUT_TTO, "tto@1"}
    assert rows[WITHOUT_TTO]["pose"]["align"] == "umeyama"
    assert rows["tto@1"]["pose"]["align"] == "first_camera"
    assert rows[WITHOUT_TTO]["depth_scale"] == "umeyama"
    # the default protocol mixes them, as documented
    dscene = json.loads((out / "default" / "scenes" / "room0.json").read_text())
    drows = {s["setting"]: s for s in dscene["settings"]}
    assert drows["no-tto"]["pose"]["align"] == "umeyama_axes"
    assert drows["tto@1"]["pose"]["align"] == "first_camera"
    # the tables say which alignment each pose row used, and why
    md = (out / "paper" / "tables.md").read_text()
    pose = md.split("## Context camera poses")[1].split("\n\n")[1]
    assert [ln.split("|")[3].strip() for ln in pose.splitlines() if ln.startswith("| VoxelTTO |")] == \
        ["umeyama", "first_camera"]
    assert "the alignments the paper states" in md and "Protocol: paper" in md
    agg = json.loads((out / "paper" / "aggregate.json").read_text())["rows"]
    assert {r["pose_align"] for r in agg} == {"umeyama", "first_camera"}


def test_eval_json_records_the_protocol(paper_run):
    out, paper, default = paper_run
    assert paper["protocol"]["name"] == "paper" and default["protocol"]["name"] == "default"
    assert paper["options"]["protocol"] == "paper"
    assert paper["protocol"]["process_res"] == 518 and default["protocol"]["process_res"] is None
    assert set(paper_overrides()) <= set(paper["protocol"]["model_overrides"])
    assert paper["protocol"]["no_tto_align"] == "umeyama"
    on_disk = json.loads((out / "paper" / "eval.json").read_text())
    assert on_disk["protocol"]["name"] == "paper"
    rt = json.loads((out / "paper" / "runtime.json").read_text())
    assert rt["process_res"] == 518 and set(rt["seconds_per_scene"]) == {WITHOUT_TTO, "tto@1"}


def test_without_tto_row_and_sweep_zero_are_the_frozen_prediction(paper_run):
    out, paper, _ = paper_run
    st = {s["name"]: s for s in paper["settings"]}
    assert st[WITHOUT_TTO]["tto_steps"] is None
    scene = json.loads((out / "paper" / "scenes" / "room0.json").read_text())
    wo = next(s for s in scene["settings"] if s["setting"] == WITHOUT_TTO)
    assert wo["tto_steps"] is None and "tto_loss" not in wo
    sw = json.loads((out / "paper" / "sweep.json").read_text())
    assert sw["iterations"] == [0, 1] and sw["zero"].startswith("w/o TTO")
    # the sweep's 0 equals the w/o TTO row's test metrics (same frozen prediction, same alignment)
    assert sw["psnr"][0] == pytest.approx(wo["test"]["psnr"], abs=1e-6)


class _Spy:
    """A backend that records which route ran."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.name, self.device = "spy", inner.device
        self.process_res, self.patch_size = inner.process_res, inner.patch_size

    def predict(self, images):
        self.calls.append("predict")
        return self.inner.predict(images)

    def optimize(self, images, cameras, steps, **kw):
        self.calls.append(("optimize", steps))
        return self.inner.optimize(images, cameras, steps, **kw)

    def predict_cameras(self, images):
        return self.inner.predict_cameras(images)


def test_sweep_zero_runs_no_tto_under_paper():
    from voxeltto.data import procedural_views
    from voxeltto.pipeline import load_backend

    v = procedural_views(5, n_views=4, height=H, width=W, kind="room")
    ctx, test = v.select([0, 1, 3]), v.select([2])
    with pytest.warns(Warning):
        spy = _Spy(load_backend("tiny", "random", "cpu", overrides=paper_overrides()))
    cfg = ProtocolConfig(renderer="R", no_tto_align="first_camera")
    tto_sweep(spy, [("s", ctx, test)], [0, 1], cfg, zero=WITHOUT_TTO)
    assert spy.calls == ["predict", ("optimize", 1)]
    spy.calls.clear()
    tto_sweep(spy, [("s", ctx, test)], [0], cfg)  # the default protocol's 0: TTO with 0 steps
    assert spy.calls == [("optimize", 0)]
    assert Setting(WITHOUT_TTO).tto_steps is None


def test_paper_size_is_518(tmp_path):
    """Images larger than 518 px run at a longest side of 518 under paper (504-px DA3 default)."""
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import get_dataset, write_replica_copy
    from voxeltto.eval.protocols import frame_selection_for
    from voxeltto.eval.scenes import load_scene
    from voxeltto.pipeline import load_backend

    write_replica_copy(procedural_views(3, n_views=3, height=392, width=588, kind="room"), tmp_path, "r")
    opts = _opts(tmp_path, protocol="paper")
    assert effective_process_res(opts) == 518 and effective_process_res(_opts(tmp_path)) is None
    with pytest.warns(Warning):
        be = load_backend("tiny", "random", "cpu")
    sel = frame_selection_for("replica", n_context=2, n_test=1)
    _, _, rec = load_scene(get_dataset("replica", str(tmp_path)), "replica", "r", sel, 0, be, 518)
    assert rec["size"] == [336, 518]  # 392x588 -> 345x518 -> cropped to multiples of 14
    _, _, rec_preset = load_scene(get_dataset("replica", str(tmp_path)), "replica", "r", sel, 0, be)
    assert max(rec_preset["size"]) == 112  # without it: the preset's size


def test_depth_loss_ablation_drops_both_terms_under_paper():
    default = {v.name: v for v in ablation_variants("depth_loss")}
    paper = {v.name: v for v in ablation_variants("depth_loss", protocol="paper")}
    assert default["no depth loss"].train_overrides == ["loss.depth=0.0"]
    assert sorted(paper["no depth loss"].train_overrides) == ["loss.align=0.0", "loss.depth=0.0"]
    assert paper["full loss"].train_overrides == []


def test_tanks_temples_depth_rows_are_na_with_the_reason(tmp_path):
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_tanks_temples_copy

    write_tanks_temples_copy(procedural_views(8, n_views=4, height=H, width=W, kind="outdoor"),
                             tmp_path / "tnt", "truck")
    opts = _opts(tmp_path / "tnt", dataset="tanks_temples", protocol="paper", settings="no-tto")
    with pytest.warns(Warning):
        run_eval(opts, tmp_path / "out")
    md = (tmp_path / "out" / "tables.md").read_text()
    assert "laser scan" in md and "no depth is computed" in md
    agg = json.loads((tmp_path / "out" / "aggregate.json").read_text())
    assert all(r["abs_rel"] is None for r in agg["rows"]) and "laser scan" in agg["depth_scale_note"]


def test_cli_protocol_flag(replica_root, tmp_path):
    from voxeltto.cli.main import main

    rc = main(["eval", "--dataset", "replica", "--root", str(replica_root), "--preset", "tiny",
               "--weights", "random", "--protocol", "paper", "--settings", "no-tto", "--context-views", "3",
               "--test-views", "1", "--renderer", "R", "--no-lpips", "--no-figures", "--quiet",
               "--out", str(tmp_path / "o")])
    assert rc == 0
    summary = json.loads((tmp_path / "o" / "eval.json").read_text())
    assert summary["protocol"]["name"] == "paper" and summary["settings"][0]["name"] == WITHOUT_TTO


def test_camera_enc_setting_is_the_camera_conditioned_vfm(replica_root, tmp_path):
    """``--settings camera-enc`` (the paper's "Camera Enc." row): no TTO, the VFM conditioned on the
    context cameras (its camera encoder runs), the head lifting with them; the pose row is the VFM's
    own camera output under first-camera alignment and the depth needs no scale."""
    from voxeltto.eval.protocols import CAMERA_ENC
    from voxeltto.pipeline import load_backend

    paper = parse_settings("no-tto,camera-enc,tto", 20, "paper")
    assert [s.name for s in paper] == [WITHOUT_TTO, CAMERA_ENC, "tto@20"]
    assert CAMERA_ENC == "Camera Enc."
    assert paper[1].camera_enc and not paper[1].uses_tto and not paper[0].camera_enc
    assert [s.name for s in parse_settings("camera-enc", 20)] == ["camera-enc"]
    with pytest.warns(Warning):
        be = load_backend("tiny", "random", "cpu")
    calls = []
    hook = be.model.vfm.cam_enc.register_forward_hook(lambda m, a, o: calls.append(1))
    try:
        run_eval(_opts(replica_root, settings="camera-enc"), tmp_path / "ce", backend=be)
    finally:
        hook.remove()
    assert len(calls) >= 1
    row = json.loads((tmp_path / "ce" / "scenes" / "room0.json").read_text())["settings"][0]
    assert row["setting"] == "camera-enc" and row["tto_steps"] is None and "tto_loss" not in row
    assert row["pose"]["align"] == "first_camera" and row["depth_scale"] == "none"
    md = (tmp_path / "ce" / "tables.md").read_text()
    assert "camera-enc: none (the head lifts with the given cameras)" in md


def test_paper_protocol_on_dtu_adds_the_camera_enc_row(tmp_path):
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_dtu_copy
    from voxeltto.eval.protocols import CAMERA_ENC

    write_dtu_copy(procedural_views(5, n_views=49, height=H, width=W, kind="object"), tmp_path / "dtu")
    opts = EvalOptions(dataset="dtu", root=str(tmp_path / "dtu"), preset="tiny", weights="random",
                       protocol="paper", lpips=False, figures=False, progress=False)
    with pytest.warns(Warning):
        run = _prepare(opts, None)
    assert [s.name for s in run.settings] == [WITHOUT_TTO, CAMERA_ENC, "tto@20"]
    with pytest.warns(Warning):  # the default protocol: only what --settings names
        base = _prepare(EvalOptions(**{**opts.to_dict(), "protocol": "default"}), None)
    assert [s.name for s in base.settings] == ["no-tto", "tto@20"]


def test_paper_protocol_voxels_are_metric_on_metric_datasets(tmp_path):
    """The paper's 0.002 m: under ``paper``, on datasets with metric cameras, a preset whose voxel is a
    frame length gets head.voxel.size_unit=metric; other datasets, the default protocol and the
    footprint-unit tiny preset keep their voxels."""
    from voxeltto.eval.options import metric_voxels, model_overrides_for

    def opts(**kw):
        return _opts(tmp_path, **{"preset": "da3-small", **kw})

    assert metric_voxels(opts(protocol="paper"))
    assert "head.voxel.size_unit=metric" in model_overrides_for(opts(protocol="paper"))
    assert not metric_voxels(opts(protocol="paper", dataset="tnt"))
    assert not metric_voxels(opts(protocol="default"))
    assert not metric_voxels(opts(protocol="paper", preset="tiny"))
    # the user's overrides come last and win
    got = model_overrides_for(opts(protocol="paper", model_overrides=["head.voxel.size_unit=frame"]))
    assert got.index("head.voxel.size_unit=metric") < got.index("head.voxel.size_unit=frame")
