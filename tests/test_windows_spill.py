"""Out-of-core windows (predict_windows(spill=...)): per-view state, fused grid and decoded scene on
disk give the in-memory run's prediction (posed and unposed, images in memory or on disk), and the
view stacks and the streamed lift preparation match their tensor twins."""

from __future__ import annotations

import pytest
import torch

from voxeltto.core import Cameras
from voxeltto.core.viewstack import ViewStack
from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.pipeline import load_backend
from voxeltto.pipeline.windows import plan_windows, predict_windows
from voxeltto.tto import TTOConfig, prepare_lift_over
from voxeltto.tto.refine import free_space_filter, refine_depth
from voxeltto.tto.scale import fit_view_scales

SEED = 616  # an unseen procedural room


@pytest.fixture(scope="module")
def seq():
    scene = make_scene(SEED, "room")
    return render_views(scene, make_trajectory(scene, 14, "video", 56, 84, seed=SEED))


@pytest.fixture(scope="module")
def backend():
    return load_backend("tiny", None)


def _stack(tmp_path, name, x):
    s = ViewStack(tmp_path, name, len(x), x.shape[1:], x.dtype)
    s[list(range(len(x)))] = x
    return s


def test_view_stack_indexing_and_errors(tmp_path):
    x = torch.randn(5, 4, 3)
    s = _stack(tmp_path, "x", x)
    assert s.shape == (5, 4, 3) and len(s) == 5
    assert torch.equal(s[2], x[2]) and torch.equal(s[[4, 0]], x[[4, 0]]) and torch.equal(s[:], x)
    assert torch.equal(s[-1], x[-1]) and torch.equal(s[1:3], x[1:3])
    s[[1, 3]] = torch.zeros(2, 4, 3)
    assert torch.equal(s[1], torch.zeros(4, 3)) and torch.equal(s[0], x[0])
    e = s.like("empty", torch.bool)
    with pytest.raises(KeyError, match="never written"):
        e[0]
    with pytest.raises(ValueError, match="must be"):
        s[0] = torch.zeros(3, 4)
    with pytest.raises(IndexError):
        s[5]
    assert not list((tmp_path / "x").glob("*.tmp.npy"))


def test_streamed_lift_preparation_equals_the_tensors(tmp_path, seq):
    """Per-view factors, refinement and free-space filter read one view at a time from disk: the
    numbers of the tensor route, bit for bit."""
    g = torch.Generator().manual_seed(1)
    # per-view scale errors, for the per-view factors to find
    depth = seq.depths.float() * (1 + 0.05 * torch.randn(len(seq), 1, 1, generator=g))
    conf = 1 + torch.rand(depth.shape, generator=g)
    imgs, cams = seq.images.float(), seq.cameras
    D, C, I = _stack(tmp_path, "d", depth), _stack(tmp_path, "c", conf), _stack(tmp_path, "i", imgs)
    k_t, info_t = fit_view_scales(depth, cams, conf=conf, images=imgs)
    k_s, info_s = fit_view_scales(D, cams, conf=C, images=I)
    assert torch.equal(k_t, k_s) and info_t == info_s and float((k_t - 1).abs().max()) > 0.01
    r_t, _ = refine_depth(depth, cams, imgs, steps=9)
    r_s, _ = refine_depth(D, cams, I, steps=9, out=D.like("r"))
    assert torch.equal(r_s[:], r_t) and not torch.equal(r_t, depth)
    f_t, fi_t = free_space_filter(r_t, cams)
    f_s, fi_s = free_space_filter(r_s, cams, out=D.like("f", torch.bool))
    assert torch.equal(f_s[:], f_t) and fi_t == fi_s
    cfg = TTOConfig(depth_refine=True, free_space=True, refine_steps=9)
    fitted = {"used": True, "per_window": []}
    pred_cams = Cameras(cams.w2c.float(), cams.K.float(), cams.height, cams.width)
    a = prepare_lift_over(imgs, cams, pred_cams, depth, conf, cfg, scale_fitted=fitted)
    b = prepare_lift_over(I, cams, pred_cams, D, C, cfg, scale_fitted=fitted)
    ha, hb = a.head_inputs(a.user_to_head or _u2h(cams)), b.head_inputs(_u2h(cams))
    assert torch.equal(ha[0].w2c, hb[0].w2c)
    assert torch.equal(hb[1][:].isnan(), ha[1].isnan()) and bool(ha[1].isnan().any())
    torch.testing.assert_close(hb[1][:], ha[1], rtol=0, atol=0, equal_nan=True)
    assert a.free_space == b.free_space and a.depth_refine == b.depth_refine


def _u2h(cams):
    from voxeltto.tto import head_frame

    return head_frame(cams)


def _matched(pred):
    """The spilled scene's Gaussians in the in-memory order (voxel key, then child)."""
    key, child = pred.scene.field("key"), pred.scene.field("child")
    by_child = torch.argsort(child, stable=True)
    order = by_child[torch.argsort(key[by_child], stable=True)]  # keys use 63 bits: no key * 2 + child
    full = pred.loaded()
    return full, order


@pytest.mark.parametrize("posed", [False, True])
def test_spilled_windows_equal_the_in_memory_run(tmp_path, seq, backend, posed):
    wins = plan_windows(len(seq), 6, 2)
    cams = seq.cameras if posed else None
    ref, rep = predict_windows(backend, seq.images, wins, cams, steps=2, progress=False)
    images = _stack(tmp_path, "images", seq.images.float()) if posed else seq.images
    got, rep2 = predict_windows(backend, images, wins, cams, steps=2, progress=False,
                                spill=tmp_path / "spill")
    assert got.gaussians is None and got.scene is not None and isinstance(got.depth, ViewStack)
    assert got.voxels == ref.voxels and len(got.scene) == len(ref.gaussians) and rep2["tiled"]
    full, order = _matched(got)
    for name in ("means", "quats", "scales", "opacities", "sh"):
        a, b = getattr(full.gaussians, name)[order], getattr(ref.gaussians, name)
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4, msg=name)
    torch.testing.assert_close(full.gaussian_conf[order], ref.gaussian_conf, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(full.depth, ref.depth, equal_nan=True, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(full.conf, ref.conf)
    torch.testing.assert_close(full.cameras.w2c, ref.cameras.w2c, atol=1e-5, rtol=0)
    assert [w.get("lifted") for w in rep["windows"]] == [w.get("lifted") for w in rep2["windows"]]


def test_reconstruct_out_of_core_writes_the_in_memory_scene(tmp_path, capsys, monkeypatch):
    """`reconstruct --out-of-core`: the same Gaussians (as a set of rows) and the same summary
    metrics as the in-memory windowed run, and no spill folder left behind."""
    import json
    import tempfile

    from voxeltto.cli.main import main
    from voxeltto.data.inputs import write_nerfstudio_scene
    from voxeltto.io.ply import read_ply

    scene = make_scene(SEED + 1, "room")
    views = render_views(scene, make_trajectory(scene, 12, "video", 28, 42, seed=SEED + 1))
    tj = write_nerfstudio_scene(views, tmp_path / "in", depth=False)
    spill_root = tmp_path / "tmp"
    spill_root.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(spill_root))
    rows, metrics = [], []
    for extra, out in (([], tmp_path / "mem"), (["--out-of-core"], tmp_path / "ooc")):
        argv = ["reconstruct", "--images", str(tmp_path / "in" / "images"), "--cameras", str(tj),
                "--window", "6", "--overlap", "2", "--tto-steps", "1", "--renderer", "R", "--no-report",
                "--quiet", "--out", str(out), *extra]
        assert main(argv) == 0, capsys.readouterr().err
        g = read_ply(out / "scene.ply")
        r = torch.cat([g.means, g.scales, g.opacities[:, None], g.sh.reshape(len(g.means), -1)], 1)
        rows.append(r.sort(0).values)  # each column sorted: order-free, and 1-Lipschitz in the values
        metrics.append(json.loads((out / "summary.json").read_text())["metrics"])
    assert len(rows[0]) == len(rows[1]) > 1000
    torch.testing.assert_close(rows[1], rows[0], atol=1e-4, rtol=1e-4)
    assert json.dumps(metrics[0]).count("PSNR") >= 1
    psnr = [m["input views"]["PSNR"] for m in metrics]
    assert abs(psnr[0] - psnr[1]) < 1e-3, psnr
    assert list(spill_root.iterdir()) == []  # the run's spill folder is gone


def test_out_of_core_without_windows_warns(seq):
    from voxeltto.core.errors import VoxelTTOWarning
    from voxeltto.pipeline.options import ReconstructOptions
    from voxeltto.pipeline.routes import RouteInput, choose_route

    def route(**kw):
        return choose_route(RouteInput(None, seq, seq.images, None, False, ReconstructOptions(**kw), None))

    with pytest.warns(VoxelTTOWarning, match="one pass"):
        assert route(out_of_core=True) == "unposed"  # 14 views: one window of 32
    assert route(out_of_core=True, window=6, overlap=2) == "windows"
