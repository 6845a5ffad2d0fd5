"""``voxeltto reconstruct / render / export / view`` end to end on a procedural scene.

The model is replaced by a stand-in backend (``OracleBackend``) that "predicts" the scene's true
depth, seen in the model's frame (first camera = identity, unit mean centre distance) with a known
rotation error on every camera but the first; its TTO returns the given cameras. Everything else is
real: input readers (transforms.json and COLMAP written here by hand), the renderer, the pose
metrics, the writers and the CLI. So the checks below are checks of the CLI and pipeline: frames,
pose errors against the known perturbation, files and their contents, atomicity, messages.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

import voxeltto.pipeline as pipeline
from voxeltto.cli.main import main
from voxeltto.core import (
    Cameras,
    Gaussians,
    backproject_depth,
    normalize_to_first_camera,
    quat_to_rotmat,
    rgb_to_sh,
    rotmat_to_quat,
)
from voxeltto.core.geometry import make_w2c

N, H, W = 4, 56, 84
PERTURB_DEG = 6.0
STRIDE = 4  # one Gaussian per 4x4 pixels keeps the CPU renders quick


# ------------------------------------------------------------------------------------------------
# the procedural scene and its files
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from voxeltto.data import procedural_views

    views = procedural_views(3, n_views=N, height=H, width=W, kind="room")
    root = tmp_path_factory.mktemp("scene")
    img_dir = root / "images"
    img_dir.mkdir()
    names = [f"frame_{i:02d}.png" for i in range(N)]
    for i, n in enumerate(names):
        arr = (views.images[i].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        Image.fromarray(arr).save(img_dir / n)
    return {"views": views, "root": root, "images": img_dir, "names": names}


def write_transforms(path, cams: Cameras, names, *, nan_at=None):
    c2w = cams.to_opengl_c2w().double().numpy()
    K = cams.K.double().numpy()
    frames = []
    for i, n in enumerate(names):
        m = c2w[i].tolist()
        if nan_at == i:
            m[0][3] = float("nan")
        frames.append({"file_path": f"images/{n}", "transform_matrix": m})
    data = {"camera_model": "OPENCV", "fl_x": K[0, 0, 0], "fl_y": K[0, 1, 1], "cx": K[0, 0, 2],
            "cy": K[0, 1, 2], "w": cams.width, "h": cams.height, "frames": frames}
    path.write_text(json.dumps(data))  # json writes NaN as the bare token NaN
    return path


def write_colmap_text(folder, cams: Cameras, names):
    folder.mkdir(parents=True, exist_ok=True)
    K = cams.K.double().numpy()
    with open(folder / "cameras.txt", "w") as f:
        f.write("# Camera list\n")
        for i in range(len(cams)):
            fx, fy, cx, cy = (repr(float(v)) for v in (K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]))
            f.write(f"{i + 1} PINHOLE {cams.width} {cams.height} {fx} {fy} {cx} {cy}\n")
    q = rotmat_to_quat(cams.R.double()).numpy()
    t = cams.t.double().numpy()
    with open(folder / "images.txt", "w") as f:
        f.write("# Image list\n")
        for i, n in enumerate(names):
            qs = " ".join(repr(float(v)) for v in q[i])
            ts = " ".join(repr(float(v)) for v in t[i])
            f.write(f"{i + 1} {qs} {ts} {i + 1} {n}\n\n")
    (folder / "points3D.txt").write_text("# 3D point list\n")
    return folder


# ------------------------------------------------------------------------------------------------
# the stand-in model
# ------------------------------------------------------------------------------------------------
def axis_rotation(deg, axis):
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    h = math.radians(deg) / 2
    return quat_to_rotmat(torch.cat([torch.tensor([math.cos(h)], dtype=torch.float64), math.sin(h) * a]))


def splats_from_depth(images, depth, cams: Cameras, sh_rest_seed=0):
    pts = backproject_depth(depth.double(), cams.K.double(), cams.w2c.double())[:, ::STRIDE, ::STRIDE]
    col = images[:, :, ::STRIDE, ::STRIDE].permute(0, 2, 3, 1).reshape(-1, 3).double()
    z = depth[:, ::STRIDE, ::STRIDE].reshape(-1).double()
    m = pts.reshape(-1, 3)
    n = len(m)
    g = torch.Generator().manual_seed(sh_rest_seed)
    rest = 1e-3 * torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
    sh = torch.cat([rgb_to_sh(col)[:, None], rest], 1)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=torch.float64), dim=-1)
    scales = (z / cams.K[0, 0, 0].double() * STRIDE * 0.6)[:, None].expand(-1, 3).clone()
    return Gaussians(m.float(), quats.float(), scales.float(), torch.full((n,), 0.9), sh.float())


class OracleBackend:
    name = "oracle-standin"
    device = "cpu"
    process_res = None  # the views are used at their size
    patch_size = None

    def predict_cameras(self, images):
        return self.predict(images).cameras

    def __init__(self, views):
        self.gt = views
        self.calls = []

    def _match(self, images):
        d = ((images[:, None] - self.gt.images[None]) ** 2).flatten(2).mean(-1)
        return d.argmin(1).tolist()

    def predict(self, images):
        idx = self._match(images)
        gt = self.gt.select(idx)
        w2c_n, sim = normalize_to_first_camera(gt.cameras.w2c.double())
        R_err = torch.stack([torch.eye(3, dtype=torch.float64)] +
                            [axis_rotation(PERTURB_DEG, (1.0, 2.0 - k, 0.5)) for k in range(1, len(idx))])
        w2c_pred = make_w2c(R_err @ w2c_n[:, :3, :3], (R_err @ w2c_n[:, :3, 3:])[..., 0])
        cams_n = Cameras(w2c_n.float(), gt.cameras.K, H, W)
        g = splats_from_depth(images, gt.depths * float(sim.s), cams_n)
        self.calls.append(("predict", len(idx)))
        return pipeline.Prediction(g, Cameras(w2c_pred.float(), gt.cameras.K, H, W), gt.depths * float(sim.s),
                                   torch.full((len(idx), H, W), 2.0), voxels=len(g) // 2,
                                   timings_s={"vfm": 0.0})

    def optimize(self, images, cameras, steps, *, progress=True, **options):
        idx = self._match(images)
        gt = self.gt.select(idx)
        g = splats_from_depth(images, gt.depths, cameras)
        self.calls.append(("optimize", steps))
        self.options = options
        self.last = g
        conf = torch.full((len(idx), H, W), 2.0)
        pred = pipeline.Prediction(g, cameras, gt.depths, conf, voxels=len(g) // 2)
        return pred, [1.0 / (k + 1) for k in range(steps)]


@pytest.fixture
def oracle(scene, monkeypatch):
    be = OracleBackend(scene["views"])
    monkeypatch.setattr("voxeltto.pipeline.run.load_backend", lambda preset, weights, device="cpu", **kw: be)
    return be


@pytest.fixture(scope="module")
def posed_run(scene, tmp_path_factory):
    """One posed reconstruct (transforms.json, 3 TTO steps) shared by the output-format tests."""
    out = tmp_path_factory.mktemp("posed") / "out"
    gt = scene["views"]
    cams_path = write_transforms(scene["root"] / "transforms.json", gt.cameras, scene["names"])
    be = OracleBackend(gt)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("voxeltto.pipeline.run.load_backend", lambda preset, weights, device="cpu", **kw: be)
        rc = main(["reconstruct", "--images", str(scene["images"]), "--cameras", str(cams_path),
                   "--tto-steps", "3", "--renderer", "R", "--quiet", "--out", str(out)])
    assert rc == 0
    # what the stand-in returned after TTO: the Gaussians the PLY must hold
    return {"out": out, "gaussians": be.last, "backend": be, "transforms": cams_path}


def run_cli(argv, capsys):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def expected_rot_err_before(n):
    return PERTURB_DEG * (n - 1) / n  # first camera exact, the others off by PERTURB_DEG


# ------------------------------------------------------------------------------------------------
# reconstruct
# ------------------------------------------------------------------------------------------------
def test_unposed(scene, oracle, tmp_path, capsys):
    out = tmp_path / "out"
    rc, stdout, err = run_cli(["reconstruct", "--images", str(scene["images"]), "--renderer", "R",
                               "--out", str(out)], capsys)
    assert rc == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["frame"] == "model" and "tto" not in s
    assert s["counts"]["views"] == N and s["counts"]["gaussians"] == N * 14 * 21
    assert s["counts"]["voxels"] == N * 14 * 21 // 2
    for stage in ("predict", "render", "write", "total"):
        assert s["timings_s"][stage] >= 0
    assert oracle.calls == [("predict", N)]
    for sub in ("depth", "conf", "renders"):
        assert sorted(p.name for p in (out / sub).glob("*.png")) == [f"frame_{i:02d}.png" for i in range(N)]
    d = np.load(out / "depth" / "frame_01.npy")
    gt = scene["views"]
    _, sim = normalize_to_first_camera(gt.cameras.w2c.double())
    np.testing.assert_allclose(d, gt.depths[1].numpy() * float(sim.s), rtol=1e-5)  # model frame
    # input views re-rendered from the written cameras land on the inputs
    assert s["metrics"]["input views"]["PSNR"] > 17
    assert "PSNR" in stdout and (out / "report.html").is_file()
    assert not list(out.glob(".partial-*"))


def check_posed_outputs(out, scene, calls, stdout=None):
    gt = scene["views"]
    s = json.loads((out / "summary.json").read_text())
    assert s["frame"] == "user" and s["posed"]
    t = s["tto"]
    assert t["steps"] == 3 and t["loss"] == [1.0, 0.5, 1.0 / 3]
    assert t["rot_err_deg"]["before"] == pytest.approx(expected_rot_err_before(N), abs=1e-3)
    assert t["trans_err"]["before"] == pytest.approx(0.0, abs=1e-4)  # the perturbation keeps centres
    assert t["rot_err_deg"]["after"] == pytest.approx(0.0, abs=0.05)
    assert t["trans_err"]["after"] == pytest.approx(0.0, abs=1e-4)
    assert calls == [("predict", N), ("optimize", 3)]
    # outputs are in the user's frame: the written COLMAP model equals the given cameras
    from voxeltto.io.colmap import model_to_cameras, read_model

    cams, names, _ = model_to_cameras(read_model(out / "colmap", points=False))
    assert names == scene["names"]
    np.testing.assert_allclose(cams.w2c.numpy(), gt.cameras.w2c.double().numpy(), atol=1e-5)
    np.testing.assert_allclose(cams.K.numpy(), gt.cameras.K.double().numpy(), atol=1e-4)
    np.testing.assert_allclose(np.load(out / "depth" / "frame_02.npy"), gt.depths[2].numpy(), rtol=1e-6)
    assert s["metrics"]["input views"]["PSNR"] > 17
    if stdout is not None:
        assert "TTO 3 steps" in stdout


def test_posed_transforms(scene, posed_run):
    check_posed_outputs(posed_run["out"], scene, posed_run["backend"].calls)
    assert (posed_run["out"] / "report.html").is_file()
    assert 'src="viewer.html"' in (posed_run["out"] / "report.html").read_text()
    s = json.loads((posed_run["out"] / "summary.json").read_text())
    assert s["files"]["viewer"] == "viewer.html" and (posed_run["out"] / "viewer.html").is_file()


@pytest.mark.skipif(__import__("voxeltto.viewer", fromlist=["find_chromium"]).find_chromium() is None,
                    reason="headless Chromium not found: `apt-get install -y chromium` (Debian)")
def test_viewer_still_matches_the_render_of_the_first_camera(posed_run, tmp_path, capsys):
    """Spark's still of a written scene from its first input camera (served: the scene's own PLY;
    offline: viewer.html, SPZ inside) against the project's R render of that camera at the same
    size: > 22 dB (29.9 here, 23.8 on the demo scene, where the home view orbited by 3 degrees gives
    20.9), so a wrong camera convention, scale or frame fails."""
    from voxeltto.viewer import screenshot

    out = posed_run["out"]
    from voxeltto.pipeline.outputs import view_stem

    first = view_stem(json.loads((out / "cameras.json").read_text())["frames"][0]["file_path"])
    rc, _, err = run_cli(["render", "--scene", str(out), "--scale", "4", "--renderer", "R", "--quiet",
                          "--out", str(tmp_path / "r")], capsys)
    assert rc == 0, err
    ref = np.asarray(Image.open(tmp_path / "r" / f"{first}.png").convert("RGB")).astype(float)
    h, w = ref.shape[:2]
    rc, _, err = run_cli(["view", "--scene", str(out), "--screenshot", str(tmp_path / "served.png"),
                          "--size", f"{w}x{h}"], capsys)
    assert rc == 0, err
    offline = screenshot((out / "viewer.html").as_uri(), tmp_path / "offline.png", width=w, height=h)
    shots = {"served": tmp_path / "served.png", "offline": offline}
    for kind, path in shots.items():
        a = np.asarray(Image.open(path).convert("RGB")).astype(float)
        keep = np.ones((h, w), bool)
        keep[:20, :120] = False  # the page's status line
        keep[-20:] = False  # and its help line
        psnr = 10 * math.log10(255**2 / float(((a - ref) ** 2)[keep].mean()))
        assert psnr > 22, (kind, psnr)


def test_posed_colmap(scene, oracle, tmp_path, capsys):
    cams_path = write_colmap_text(tmp_path / "sparse" / "0", scene["views"].cameras, scene["names"])
    out = tmp_path / "out"
    rc, stdout, err = run_cli(["reconstruct", "--images", str(scene["images"]), "--cameras", str(cams_path),
                               "--tto-steps", "3", "--renderer", "R", "--no-report", "--quiet",
                               "--out", str(out)], capsys)
    assert rc == 0, err
    check_posed_outputs(out, scene, oracle.calls, stdout)
    assert not (out / "report.html").exists()


@pytest.mark.parametrize(("flag", "want"), [(None, {"depth_refine": None}), ("on", {"depth_refine": True}),
                                          ("off", {"depth_refine": False})])
def test_depth_refine_flag_reaches_the_backend(scene, oracle, tmp_path, capsys, flag, want):
    """auto (the default) leaves the preset's choice to the backend: depth_refine=None (every
    backend takes the option: it is part of the Backend protocol's optimize)."""
    cams_path = write_transforms(tmp_path / "transforms.json", scene["views"].cameras, scene["names"])
    extra = [] if flag is None else ["--depth-refine", flag]
    rc, _, err = run_cli(["reconstruct", "--images", str(scene["images"]), "--cameras", str(cams_path),
                          "--tto-steps", "1", "--renderer", "R", "--no-report", "--quiet",
                          "--out", str(tmp_path / "out"), *extra], capsys)
    assert rc == 0, err
    assert oracle.options == want


def test_posed_our_cameras_json(scene, oracle, tmp_path, capsys):
    from voxeltto.io.cameras_json import write_cameras_json

    cams_path = write_cameras_json(tmp_path / "cameras.json", scene["views"].cameras, scene["names"])
    out = tmp_path / "out"
    rc, stdout, err = run_cli(["reconstruct", "--images", str(scene["images"]), "--cameras", str(cams_path),
                               "--tto-steps", "3", "--renderer", "R", "--no-report", "--quiet",
                               "--out", str(out)], capsys)
    assert rc == 0, err
    check_posed_outputs(out, scene, oracle.calls, stdout)
    # one camera fewer than images: the message names the image and the flag
    write_cameras_json(cams_path, scene["views"].cameras[:3], scene["names"][:3])
    fails_with(["reconstruct", "--images", str(scene["images"]), "--cameras", str(cams_path),
                "--out", str(tmp_path / "o")], capsys, "frame_03.png", "--skip-unmatched")


def test_scene_ply_reference_layout(posed_run):
    """Decode scene.ply with plyfile alone, by the reference 3DGS layout and activations."""
    from plyfile import PlyData

    from voxeltto.io.ply import read_ply, write_ply

    path = posed_run["out"] / "scene.ply"
    g = posed_run["gaussians"]
    v = PlyData.read(str(path))["vertex"].data
    k = g.sh.shape[1]  # degree 1 -> 4 coefficients per channel
    rest = [f"f_rest_{i}" for i in range(3 * (k - 1))]
    assert list(v.dtype.names) == (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + rest
                                   + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2",
                                      "rot_3"])
    col = lambda *names: np.stack([np.asarray(v[n], np.float64) for n in names], -1)  # noqa: E731
    np.testing.assert_allclose(col("x", "y", "z"), g.means.double().numpy(), atol=1e-6)
    sigmoid = 1 / (1 + np.exp(-col("opacity")[:, 0]))
    np.testing.assert_allclose(sigmoid, g.opacities.double().numpy(), atol=1e-6)
    np.testing.assert_allclose(np.exp(col("scale_0", "scale_1", "scale_2")), g.scales.double().numpy(),
                               rtol=1e-5)
    q = col("rot_0", "rot_1", "rot_2", "rot_3")
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q_ref = torch.nn.functional.normalize(g.quats.double(), dim=-1).numpy()
    assert np.allclose(q, q_ref, atol=1e-6) or np.allclose(q, -q_ref, atol=1e-6)
    np.testing.assert_allclose(col("f_dc_0", "f_dc_1", "f_dc_2"), g.sh[:, 0].double().numpy(), atol=1e-6)
    # f_rest is channel-major: all of red's higher coefficients, then green's, then blue's
    fr = col(*rest).reshape(-1, 3, k - 1)
    np.testing.assert_allclose(fr, g.sh[:, 1:].double().permute(0, 2, 1).numpy(), atol=1e-7)
    # our reader gives the same scene, and writing it again reproduces the file byte for byte
    back = read_ply(path)
    np.testing.assert_allclose(back.opacities.numpy(), g.opacities.numpy(), atol=1e-6)
    np.testing.assert_allclose(back.sh.numpy(), g.sh.numpy(), atol=1e-7)
    again = path.parent / "again.ply"
    write_ply(again, read_ply(path, dtype=torch.float64))
    try:
        assert again.read_bytes() == path.read_bytes()
    finally:
        again.unlink()


def test_max_views_and_tto_zero(scene, oracle, tmp_path, capsys):
    cams_path = write_transforms(tmp_path / "transforms.json", scene["views"].cameras, scene["names"])
    # transforms.json beside a copy of the images so file_path resolves
    (tmp_path / "images").symlink_to(scene["images"], target_is_directory=True)
    out = tmp_path / "out"
    rc, _, err = run_cli(["reconstruct", "--images", str(tmp_path / "images"), "--cameras", str(cams_path),
                          "--tto-steps", "0", "--max-views", "3", "--renderer", "R", "--quiet", "--no-report",
                          "--out", str(out)], capsys)
    assert rc == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["views"] == ["frame_00.png", "frame_02.png", "frame_03.png"]  # evenly spaced, ends kept
    assert s["tto"]["steps"] == 0 and s["tto"]["loss"] == []
    assert s["tto"]["rot_err_deg"]["before"] == pytest.approx(expected_rot_err_before(3), abs=1e-3)
    assert oracle.calls == [("predict", 3), ("optimize", 0)]


def test_failed_run_leaves_no_partial_outputs(scene, oracle, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    argv = ["reconstruct", "--images", str(scene["images"]), "--renderer", "R", "--quiet", "--out", str(out)]
    assert run_cli(argv, capsys)[0] == 0  # a previous good output
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def boom(*a, **k):
        raise OSError(28, "disk full (simulated)")

    monkeypatch.setattr("voxeltto.pipeline.outputs.save_png", boom)
    rc, _, err = run_cli(argv, capsys)
    assert rc == 2 and "disk full" in err
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging folder left beside it


# ------------------------------------------------------------------------------------------------
# failure messages
# ------------------------------------------------------------------------------------------------
def fails_with(argv, capsys, *needles):
    rc, _, err = run_cli(argv, capsys)
    assert rc == 2, err
    for n in needles:
        assert n in err, f"{n!r} not in {err!r}"
    return err


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    fails_with(["reconstruct", "--images", str(tmp_path / "empty"), "--out", str(tmp_path / "o")], capsys,
               str(tmp_path / "empty"), "empty", "--images")


def test_non_image_files(tmp_path, capsys):
    d = tmp_path / "docs"
    d.mkdir()
    (d / "notes.txt").write_text("not a photo")
    fails_with(["reconstruct", "--images", str(d), "--out", str(tmp_path / "o")], capsys, str(d), "image")
    fake = tmp_path / "photo.png"
    fake.write_text("definitely not a PNG")
    fails_with(["reconstruct", "--images", str(fake), "--out", str(tmp_path / "o")], capsys, "photo.png")


def test_camera_count_mismatch(scene, tmp_path, capsys):
    path = write_transforms(scene["root"] / "transforms_3.json", scene["views"].cameras[:3],
                            scene["names"][:3])
    fails_with(["reconstruct", "--images", str(scene["images"]), "--cameras", str(path),
                "--out", str(tmp_path / "o")], capsys, "frame_03.png", "--skip-unmatched")


def test_nan_in_cameras(scene, tmp_path, capsys):
    path = write_transforms(scene["root"] / "transforms_nan.json", scene["views"].cameras, scene["names"],
                            nan_at=2)
    err = fails_with(["reconstruct", "--images", str(scene["images"]), "--cameras", str(path),
                      "--out", str(tmp_path / "o")], capsys, "transforms_nan.json")
    assert "nan" in err.lower() or "finite" in err.lower()


def test_unknown_preset(scene, tmp_path, capsys):
    fails_with(["reconstruct", "--images", str(scene["images"]), "--preset", "da3-humongous",
                "--out", str(tmp_path / "o")], capsys, "da3-humongous", "da3-small", "available")
    fails_with(["info", "--preset", "da3-humongous"], capsys, "unknown preset", "da3-base")


def test_missing_weights(scene, tmp_path, capsys):
    missing = tmp_path / "nowhere" / "model.safetensors"
    fails_with(["reconstruct", "--images", str(scene["images"]), "--weights", str(missing),
                "--out", str(tmp_path / "o")], capsys, str(missing), "download", "--weights")


def test_help_has_examples(capsys):
    for cmd in ("reconstruct", "render", "info", "export", "view"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        assert "examples:" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------------
# render / export / view / info on the posed output
# ------------------------------------------------------------------------------------------------
def test_render_same_cameras_reproduces_renders(posed_run, tmp_path, capsys):
    out = posed_run["out"]
    # default cameras (the scene's cameras.json) and the user's transforms.json give the same frames
    for argv, sub in ((["--scene", str(out)], "a"),
                      (["--scene", str(out), "--cameras", str(posed_run["transforms"])], "b"),
                      (["--scene", str(out), "--cameras", str(out / "cameras.json")], "c")):
        rc, _, err = run_cli(["render", *argv, "--renderer", "R", "--quiet", "--out", str(tmp_path / sub)],
                             capsys)
        assert rc == 0, err
    for n in ("frame_00", "frame_03"):
        ref = np.asarray(Image.open(out / "renders" / f"{n}.png"))
        for sub in ("a", "b", "c"):
            np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / sub / f"{n}.png")), ref)
        np.testing.assert_allclose(np.load(tmp_path / "a" / f"{n}_depth.npy"),
                                   np.load(out / "renders" / f"{n}_depth.npy"), rtol=1e-6)


def test_render_trajectory_video(posed_run, tmp_path, capsys):
    rc, stdout, err = run_cli(["render", "--scene", str(posed_run["out"]), "--trajectory", "interpolate",
                               "--frames", "5", "--renderer", "R", "--quiet", "--out", str(tmp_path)], capsys)
    assert rc == 0, err
    vids = list(tmp_path.glob("interpolate.*"))
    assert len(vids) == 1 and vids[0].suffix in (".mp4", ".gif") and vids[0].stat().st_size > 0
    if vids[0].suffix == ".gif":
        im = Image.open(vids[0])
        assert im.n_frames == 5 and im.size == (W, H)
        # interpolate passes through the input views: first frame = render of view 0 (GIF palette aside)
        ref = np.asarray(Image.open(posed_run["out"] / "renders" / "frame_00.png").convert("RGB"), float)
        im.seek(0)
        assert np.abs(np.asarray(im.convert("RGB"), float) - ref).mean() < 4.0


def test_export_formats(posed_run, tmp_path, capsys):
    from voxeltto.io.colmap import model_to_cameras, read_model
    from voxeltto.io.glb import read_glb_points
    from voxeltto.io.ply import read_ply
    from voxeltto.io.splat import read_splat

    out, g = posed_run["out"], posed_run["gaussians"]
    for fmt, name in (("ply", "s.ply"), ("splat", "s.splat"), ("glb-points", "s.glb"), ("colmap", "model")):
        rc, _, err = run_cli(["export", "--scene", str(out), "--format", fmt, "--out", str(tmp_path / name)],
                             capsys)
        assert rc == 0, err
    assert (tmp_path / "s.ply").read_bytes() == (out / "scene.ply").read_bytes()
    np.testing.assert_allclose(read_ply(tmp_path / "s.ply").means.numpy(), g.means.numpy(), atol=1e-6)
    assert len(read_splat(tmp_path / "s.splat")) == len(g)
    pts, _ = read_glb_points(tmp_path / "s.glb")
    assert len(pts) == len(g)
    model = read_model(tmp_path / "model")
    cams, names, _ = model_to_cameras(model)
    assert names == [f"frame_{i:02d}.png" for i in range(N)]
    np.testing.assert_allclose(cams.w2c.numpy(), posed_run["backend"].gt.cameras.w2c.double().numpy(),
                               atol=1e-5)
    assert len(model.points) == len(g)  # every stand-in Gaussian has opacity 0.9 > 0.5
    np.testing.assert_allclose(model.points.xyz, g.means.double().numpy(), atol=1e-6)


def test_view_static_page_and_missing_scene(posed_run, tmp_path, capsys):
    page = tmp_path / "viewer.html"
    rc, _, err = run_cli(["view", "--scene", str(posed_run["out"]), "--html", str(page)], capsys)
    assert rc == 0, err
    text = page.read_text()
    assert "window.VOXELTTO_SCENE" in text and f'"count": {len(posed_run["gaussians"])}' in text
    fails_with(["view", "--scene", str(tmp_path / "nope")], capsys, "nope", "reconstruct")
    fails_with(["render", "--scene", str(tmp_path), "--out", str(tmp_path / "r")], capsys, "scene.ply",
               "voxeltto reconstruct")


def test_view_screenshot(posed_run, tmp_path, capsys):
    from voxeltto.viewer import find_chromium

    if find_chromium() is None:
        pytest.skip("headless Chromium not found: `apt-get install -y chromium` (Debian)")
    shot = tmp_path / "still.png"
    rc, _, err = run_cli(["view", "--scene", str(posed_run["out"]), "--screenshot", str(shot),
                          "--size", "336x224"], capsys)
    assert rc == 0, err
    a = np.asarray(Image.open(shot).convert("RGB")).astype(float)[40:-40]  # leave out the text overlays
    # the viewer starts at input camera 0: its picture resembles the input photo, not the empty page
    ref = Image.open(posed_run["out"] / "renders" / "frame_00.png").convert("RGB").resize((336, 224))
    inp = np.asarray(ref, float)[40:-40]
    bg = np.full_like(a, 20.0)
    assert np.abs(a - bg).mean() > 20
    assert np.abs(a - inp).mean() < 0.6 * np.abs(bg - inp).mean()


def test_info_json(capsys):
    rc, stdout, err = run_cli(["info", "--preset", "tiny", "--json"], capsys)
    assert rc == 0, err
    rows = json.loads(stdout)["modules"]
    from voxeltto.model import VoxelTTO, VoxelTTOConfig

    m = VoxelTTO(VoxelTTOConfig.preset("tiny"))  # tiny: cheap to build for real, to check the counts
    assert rows["VFM"]["total"] == sum(p.numel() for p in m.vfm.parameters())
    head = sum(p.numel() for p in m.head.parameters())
    assert sum(r["total"] for k, r in rows.items() if k not in ("VFM", "total") and "LoRA" not in k) == head
    assert rows["total"]["trainable"] == head + rows["LoRA adapters (rank 8)"]["total"]


def test_evaluate_views_places_test_cameras(scene):
    """Held-out-style evaluation: posed output in the user frame, unposed output mapped into it."""
    gt = scene["views"]
    be = OracleBackend(gt)
    images = gt.images
    dummy = torch.zeros(N, H, W)

    def rec_of(pred, posed):
        v = gt.select(list(range(N)))
        return pipeline.Reconstruction(v, posed, pred.gaussians, pred.cameras, pred.depth, pred.conf,
                                       gt.images, dummy, dummy, {})

    rec_p = rec_of(be.optimize(images, gt.cameras, 0)[0], True)
    rec_u = rec_of(be.predict(images), False)  # model frame, cameras 1..3 rotated by 6 degrees
    test = gt.select([1, 3])
    m_p, r_p, d_p = pipeline.evaluate_views(rec_p, test, renderer="R")
    m_u, r_u, d_u = pipeline.evaluate_views(rec_u, test, input_cameras=gt.cameras, renderer="R")
    assert m_p["PSNR"] > 17 and m_p["AbsRel"] < 0.05 and m_p["delta_1.25"] > 0.9
    # the first-camera alignment is exact for the stand-in (camera 0 and the centres are exact)
    assert abs(m_u["PSNR"] - m_p["PSNR"]) < 0.05 and abs(m_u["AbsRel"] - m_p["AbsRel"]) < 1e-3
    np.testing.assert_allclose(d_u.numpy(), d_p.numpy(), rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match="input_cameras"):
        pipeline.evaluate_views(rec_u, test, renderer="R")
    # and the mapping matters: the model-frame scene seen from raw user cameras is far off
    rec_u.posed = True
    m_wrong, _, _ = pipeline.evaluate_views(rec_u, test, renderer="R")
    assert m_wrong["PSNR"] < m_p["PSNR"] - 3
