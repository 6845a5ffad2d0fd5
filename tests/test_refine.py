"""Refinement (voxeltto.refine): the loss falls, density control follows its rule, camera
refinement recovers a perturbed view, and the `refine` command writes a new folder only.

The scenes are small: a procedural room at 48x64, its true depth lifted to one Gaussian per pixel
(subsampled), so that the images a test renders from them are explained exactly by the scene.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.geometry import backproject_depth, rotation_angle_deg
from voxeltto.data.procedural import procedural_views
from voxeltto.refine import (
    DensityStats,
    RefineConfig,
    densify_and_prune,
    gaussians_from_points,
    refine,
    rotvec_to_rotmat,
    screen_grad_norm,
    to_params,
)
from voxeltto.render import render
from voxeltto.tto.adam import Adam

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small():
    """(views at 48x64, Gaussians lifted from their true depth, images rendered from them by R)."""
    v = procedural_views(4242, 4, 48, 64, "room", "video")
    pts = backproject_depth(v.depths, v.cameras.K, v.cameras.w2c)  # (N, H, W, 3)
    ok = v.depths > 0
    cols = v.images.permute(0, 2, 3, 1)
    keep = ok.clone()
    keep[:, 1::2] = False  # every other row: ~6 k Gaussians
    g = gaussians_from_points(pts[keep], cols[keep], sh_degree=1, opacity=0.95)
    g = Gaussians(g.means, g.quats, g.scales * 0.7, g.opacities, g.sh)
    with torch.no_grad():
        imgs = torch.cat([render(g, v.cameras[i], mode="R").rgb for i in range(len(v))]).clamp(0, 1)
    return v, g, imgs


def _psnr_all(g, cams, imgs, mode="R"):
    with torch.no_grad():
        vals = [float(-10 * torch.log10(((render(g, cams[i], mode=mode).rgb.clamp(0, 1) - imgs[i:i + 1]) ** 2)
                                        .mean())) for i in range(len(cams))]
    return sum(vals) / len(vals)


@pytest.mark.parametrize("mode", ["R", "V"])
def test_loss_falls_on_a_small_scene(small, mode):
    v, g, imgs = small
    gen = torch.Generator().manual_seed(0)
    noisy = Gaussians(g.means + 0.01 * torch.randn(g.means.shape, generator=gen), g.quats, g.scales * 1.5,
                      g.opacities * 0.6, g.sh + 0.3 * torch.randn(g.sh.shape, generator=gen))
    before = _psnr_all(noisy, v.cameras, imgs, mode)
    res = refine(noisy, imgs, v.cameras, RefineConfig(steps=40, render_mode=mode, densify=False,
                                                      eval_every=10), progress=False)
    after = _psnr_all(res.gaussians, v.cameras, imgs, mode)
    assert res.steps == 40 and not res.interrupted
    assert after > before + 3.0, (before, after)
    # the curve's training PSNR rises from its first point to its last
    assert len(res.curve) == 4 and res.curve[-1]["input_psnr"] > res.curve[0]["input_psnr"]


def test_recolor_takes_the_colours_of_the_unoccluded_pixels(small):
    """Colours scrambled, then re-estimated from the views: each seen Gaussian gets the mean colour
    of the pixels its centre lands on; the scene's PSNR comes back up."""
    from voxeltto.refine import recolor_from_views

    v, g, imgs = small
    gen = torch.Generator().manual_seed(1)
    perm = torch.randperm(len(g), generator=gen)
    scrambled = Gaussians(g.means, g.quats, g.scales, g.opacities, g.sh[perm])
    before = _psnr_all(scrambled, v.cameras, imgs)
    fixed, seen = recolor_from_views(scrambled, imgs, v.cameras)
    after = _psnr_all(fixed, v.cameras, imgs)
    assert float((seen > 0).float().mean()) > 0.5
    assert after > before + 8.0, (before, after)
    assert torch.equal(fixed.sh[seen == 0], scrambled.sh[seen == 0])  # unseen: untouched
    assert torch.all(fixed.sh[seen > 0, 1:] == 0)


def test_screen_gradient_of_a_mean_on_the_optical_axis():
    """|dL/du| in NDC units for L = c u (u the pixel column): |c| W / 2, whatever the mean's depth."""
    K = torch.tensor([[[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]])
    w2c = torch.eye(4)[None]
    cam = Cameras(w2c, K, 48, 64)
    for z in (1.0, 3.0):
        mean = torch.tensor([[0.0, 0.0, z]], requires_grad=True)
        u = K[0, 0, 0] * mean[:, 0] / mean[:, 2] + K[0, 0, 2]
        (0.25 * u).sum().backward()
        norm, seen = screen_grad_norm(mean.detach(), mean.grad, cam)
        assert bool(seen[0])
        assert float(norm[0]) == pytest.approx(0.25 * 64 / 2, rel=1e-5)
    behind, seen = screen_grad_norm(torch.tensor([[0.0, 0.0, -1.0]]), torch.ones(1, 3), cam)
    assert not bool(seen[0])


def test_density_control_follows_the_rule():
    """Four Gaussians: small + large gradient (cloned), large + large gradient (split in two),
    small gradient (kept), transparent (pruned): 4 + 1 + 1 - 1 = 5 rows; Adam's moments follow."""
    g = Gaussians(torch.tensor([[0.0, 0, 2], [1, 0, 2], [2, 0, 2], [3, 0, 2]]),
                  torch.tensor([[1.0, 0, 0, 0]] * 4),
                  torch.tensor([[0.001] * 3, [0.5, 0.1, 0.1], [0.001] * 3, [0.001] * 3]),
                  torch.tensor([0.5, 0.5, 0.5, 0.001]), torch.zeros(4, 1, 3))
    params = to_params(g)
    opts = {k: Adam([p], lr=1e-3) for k, p in params.items()}
    for o in opts.values():  # one step, so that every row has moments
        o.params[0].grad = torch.ones_like(o.params[0])
        o.step()
    m_before = opts["means"].state[0]["m"].clone()
    x0 = params["means"].detach().clone()
    s0 = params["log_scales"].detach().exp()
    stats = DensityStats(torch.tensor([1e-3, 1e-3, 1e-5, 1e-3], dtype=torch.float64) * 4,
                         torch.full((4,), 4.0, dtype=torch.float64))
    rec = densify_and_prune(params, opts, stats, extent=1.0, grad_threshold=2e-4, dense_frac=0.01,
                            prune_opacity=0.005, max_gaussians=100,
                            generator=torch.Generator().manual_seed(0))
    assert rec == {"cloned": 1, "split": 1, "pruned": 1, "gaussians": 5}
    means = params["means"].detach()
    assert means.shape == (5, 3) and params["means"].requires_grad
    # kept rows first (the clone's source and the small-gradient one), then the clone, then the two children
    assert torch.equal(means[0], x0[0]) and torch.equal(means[1], x0[2])
    assert torch.equal(means[2], x0[0])  # the clone, in place
    s = params["log_scales"].detach().exp()
    assert torch.allclose(s[3:], s0[1:2].expand(2, 3) / 1.6, rtol=1e-5)
    assert (means[3:] - x0[1]).abs().max() < 4 * 0.5  # drawn from the split parent
    assert not torch.equal(means[3], means[4])
    m = opts["means"].state[0]["m"]
    assert torch.equal(m[:2], m_before[[0, 2]]) and torch.equal(m[2:], torch.zeros(3, 3))
    assert opts["means"].params[0] is params["means"]
    # the budget: with room for one more row only the largest gradient grows
    params = to_params(g)
    opts = {k: Adam([p], lr=1e-3) for k, p in params.items()}
    stats = DensityStats(torch.tensor([2e-3, 1e-3, 1e-5, 1e-3], dtype=torch.float64),
                         torch.ones(4, dtype=torch.float64))
    rec = densify_and_prune(params, opts, stats, extent=1.0, grad_threshold=2e-4, dense_frac=0.01,
                            prune_opacity=0.005, max_gaussians=5, generator=torch.Generator().manual_seed(0))
    assert rec["cloned"] == 1 and rec["split"] == 0 and rec["gaussians"] == 4


def test_3d_filter_closes_the_lattice_seen_at_4x():
    """A plane of small Gaussians one pixel footprint apart (as a 16x16 view sampled it): at 4x
    the resolution the plane is mostly holes; with the 3D filter of that view's sampling it is
    covered. The variance is s (z / f)^2 where the view holds the mean, 0 elsewhere."""
    from voxeltto.render.filter3d import FILTER_SCALE, fold, sampling_variance, unfold

    f, z, n = 16.0, 2.0, 16
    K = torch.tensor([[[f, 0, 8.0], [0, f, 8.0], [0, 0, 1]]])
    cam = Cameras(torch.eye(4)[None], K, 16, 16)
    pix = (torch.arange(n) + 0.5 - 8.0) * z / f  # pixel centres on the plane z = 2
    yy, xx = torch.meshgrid(pix, pix, indexing="ij")
    means = torch.stack([xx.flatten(), yy.flatten(), torch.full((n * n,), z)], 1)
    means = torch.cat([means, torch.tensor([[0.0, 0.0, -1.0]])])  # behind the camera: never seen
    m = len(means)
    foot = z / f
    g = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).expand(m, 4).contiguous(),
                  torch.tensor([[0.25 * foot, 0.25 * foot, 0.01 * foot]]).expand(m, 3).contiguous(),
                  torch.full((m,), 0.99), torch.full((m, 1, 3), 1.0))
    var = sampling_variance(g.means, cam)
    assert torch.allclose(var[:-1], torch.full((m - 1,), FILTER_SCALE * (z / f) ** 2))
    assert var[-1] == 0
    big = Cameras(torch.eye(4)[None], K * torch.tensor([[4.0], [4.0], [1.0]]), 64, 64)
    inner = (slice(4, 60), slice(4, 60))  # inside the plane's silhouette

    def holes(gs):
        with torch.no_grad():
            a = render(gs, big, mode="R").alpha[0][inner]
        return float((a < 0.5).float().mean())

    assert holes(g) > 0.3
    filtered = fold(g, var)
    assert holes(filtered) < 0.01
    assert torch.equal(filtered.opacities, g.opacities)  # keep_opacity: an opaque surface stays opaque
    back = unfold(filtered, var)
    assert torch.allclose(back.scales, g.scales, rtol=1e-4, atol=1e-7)
    mip = fold(g, var, keep_opacity=False)  # Mip-Splatting's integral-keeping opacity
    ratio = torch.prod(g.scales / mip.scales, dim=1)
    assert torch.allclose(mip.opacities, g.opacities * ratio)
    assert torch.allclose(unfold(mip, var, keep_opacity=False).opacities, g.opacities, rtol=1e-4)


def test_rotvec_to_rotmat_is_rodrigues():
    w = torch.tensor([[0.0, 0.0, 0.3], [1e-6, -2e-6, 0.0], [0.4, -0.2, 0.1]], dtype=torch.float64)
    R = rotvec_to_rotmat(w)
    assert torch.allclose(R[0], torch.tensor([[math.cos(0.3), -math.sin(0.3), 0], [math.sin(0.3),
                                                                                   math.cos(0.3), 0],
                                              [0, 0, 1]], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=torch.float64).expand(3, 3, 3),
                          atol=1e-12)
    assert torch.allclose(torch.linalg.matrix_exp(torch.tensor([[0, -w[2, 2], w[2, 1]], [w[2, 2], 0, -w[2,
                                                                                                        0]],
                                                                [-w[2, 1], w[2, 0], 0]])), R[2], atol=1e-12)
    torch.autograd.gradcheck(rotvec_to_rotmat, (w.clone().requires_grad_(True),))


def test_camera_refinement_recovers_a_perturbed_view(small):
    """View 1 turned by 3 degrees and its focal length off by 5 %: refined to < 0.5 degree, the
    scene held fixed (its rates 0), so that the cameras alone must explain the images."""
    v, g, imgs = small
    cams = v.cameras
    axis = torch.tensor([0.3, 1.0, 0.2])
    R = rotvec_to_rotmat(axis / axis.norm() * math.radians(3.0))
    w2c = cams.w2c.clone()
    w2c[1, :3, :3] = R @ w2c[1, :3, :3]
    w2c[1, :3, 3] = R @ w2c[1, :3, 3]  # turned about its own centre
    K = cams.K.clone()
    K[1, :2, :2] *= 1.05
    bad = Cameras(w2c, K, cams.height, cams.width)
    assert float(rotation_angle_deg(bad.w2c[1, :3, :3], cams.w2c[1, :3, :3])) == pytest.approx(3.0, abs=1e-3)
    frozen = {k: 0.0 for k in ("lr_means", "lr_means_final", "lr_scales", "lr_quats", "lr_opacities",
                               "lr_sh0",
                                "lr_shN")}
    cfg = RefineConfig(steps=200, render_mode="R", densify=False, pose_opt=True, lr_pose=2e-2, lr_focal=2e-2,
                       ssim_weight=0.0, filter3d=False, **frozen)
    res = refine(g, imgs, bad, cfg, posed=True, progress=False)
    err = float(rotation_angle_deg(res.cameras.w2c[1, :3, :3], cams.w2c[1, :3, :3]))
    assert res.pose_opt
    assert err < 0.5, err
    assert float(res.cameras.K[1, 0, 0] / cams.K[1, 0, 0]) == pytest.approx(1.0, abs=0.02)  # from 1.05
    assert torch.equal(res.cameras.K[1, :2, 2], bad.K[1, :2, 2])  # the principal point stays
    assert torch.equal(res.cameras.w2c[0], bad.w2c[0])  # view 0 holds the frame


def test_given_cameras_stay_fixed(small):
    v, g, imgs = small
    res = refine(g, imgs, v.cameras, RefineConfig(steps=4, render_mode="R"), posed=True, progress=False)
    assert not res.pose_opt and torch.equal(res.cameras.w2c, v.cameras.w2c.float())


# ------------------------------------------------------------------------------------------------
# the command: a new folder, the old one byte for byte; Ctrl-C
# ------------------------------------------------------------------------------------------------
def _scene_folder(tmp: Path, small) -> tuple[Path, Path]:
    """A reconstruct-style output of the small scene (written by write_reconstruction) and its images."""
    from voxeltto.data.views import Views
    from voxeltto.io.cameras_json import write_cameras_json
    from voxeltto.io.media import save_png
    from voxeltto.pipeline import write_reconstruction
    from voxeltto.pipeline.scene import Reconstruction, render_views

    v, g, imgs = small
    names = [f"v{i}.png" for i in range(len(v))]
    img_dir = tmp / "images"
    img_dir.mkdir()
    for i, n in enumerate(names):
        save_png(img_dir / n, imgs[i])
    cams_file = write_cameras_json(tmp / "cams.json", v.cameras, names)
    half = v.cameras.resize(24, 32)
    small_views = Views(torch.nn.functional.interpolate(imgs, size=(24, 32), mode="area"), half, None, names,
                        {"has_cameras": True})
    r, d, a = render_views(g, half, "R")
    summary = {"posed": True, "views": names, "size": [24, 32], "counts": {"views": 4, "gaussians": len(g)},
               "sizing": {"input": [48, 64], "scaled": [24, 32], "size": [24, 32], "resized": True,
                          "cropped": False},
               "metrics": {"input views": {"PSNR": 0.0}}, "metrics_at": {}, "timings_s": {},
               "inputs": {"images": [str(img_dir)], "cameras": str(cams_file), "masks": None,
                          "mask_color": None}}
    rec = Reconstruction(small_views, True, g, half, d, torch.ones_like(d), r, d, a, summary)
    out = tmp / "scene"
    write_reconstruction(rec, out, report=False, progress=False)
    return out, img_dir


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_refine_command_writes_a_new_folder_and_leaves_the_scene(small, tmp_path, capsys):
    from voxeltto.cli.main import main

    scene, _ = _scene_folder(tmp_path, small)
    before = _hashes(scene)
    out = tmp_path / "refined"
    rc = main(["refine", "--scene", str(scene), "--steps", "6", "--render-mode", "R", "--no-report",
               "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert _hashes(scene) == before
    s = json.loads((out / "summary.json").read_text())
    assert s["refine"]["steps"] == 6 and s["refine"]["config"]["render_mode"] == "R"
    assert s["refined_from"] == str(scene.resolve())
    assert (out / "scene.ply").is_file() and (out / "renders" / "v0.png").is_file()
    assert "refined 6 steps" in capsys.readouterr().out
    # --out = --scene is refused (an input), before any work
    rc = main(["refine", "--scene", str(scene), "--steps", "2", "--quiet", "--out", str(scene)])
    assert rc == 2 and _hashes(scene) == before
    # a scene whose summary cannot be read: one line, exit 2
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "scene.ply").write_bytes((scene / "scene.ply").read_bytes())
    (broken / "summary.json").write_text("{not json")
    capsys.readouterr()
    rc = main(["refine", "--scene", str(broken), "--steps", "2", "--quiet", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "summary.json: cannot read" in err and "Traceback" not in err


def _run_and_interrupt(args: list[str], tmp: Path, marker: str) -> tuple[int, str]:
    """Run the CLI, send SIGINT once ``marker`` appeared on its stderr (tqdm's bar: read by character)."""
    import threading

    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-m", "voxeltto.cli.main", *args], stderr=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, env=env, cwd=tmp)
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(iter(lambda: p.stderr.read(1), "")), daemon=True)
    reader.start()
    t0 = time.time()
    while marker not in "".join(err) and p.poll() is None and time.time() - t0 < 120:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    p.wait(timeout=120)
    reader.join(timeout=10)
    return p.returncode, "".join(err)


def test_ctrl_c_mid_refine_leaves_nothing_unless_asked(small, tmp_path):
    scene, _ = _scene_folder(tmp_path, small)
    before = _hashes(scene)
    args = ["refine", "--scene", str(scene), "--steps", "100000", "--render-mode", "R", "--no-report",
            "--out", str(tmp_path / "r1")]
    rc, err = _run_and_interrupt(args, tmp_path, "refine (R)")
    assert rc == 130 and "interrupted, nothing written" in err and "Traceback" not in err, err
    assert not (tmp_path / "r1").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging leftovers
    # after the third step: the kept scene is a refined one
    rc, err = _run_and_interrupt([*args[:-1], str(tmp_path / "r2"), "--keep-partial"], tmp_path, "| 3/")
    assert rc == 0 and "Traceback" not in err, err
    s = json.loads((tmp_path / "r2" / "summary.json").read_text())
    assert s["refine"]["interrupted"] and 3 <= s["refine"]["steps"] < 100000
    assert _hashes(scene) == before


def test_eval_setting_refine_at_n_refines_the_tto_scene(small):
    """``refine@N`` in voxeltto eval: TTO's scene, then N refinement steps against the context views."""
    from voxeltto.eval.protocols import parse_settings, reconstruct_setting
    from voxeltto.pipeline import Prediction

    v, g, imgs = small
    gen = torch.Generator().manual_seed(2)
    noisy = Gaussians(g.means, g.quats, g.scales, g.opacities, g.sh + 0.3 * torch.randn(g.sh.shape,
                                                                                        generator=gen))

    class Backend:
        device = "cpu"

        def optimize(self, images, cameras, steps, progress=False):
            return Prediction(noisy, cameras, v.depths, torch.ones_like(v.depths), 0), [0.0]

    ctx = v.select(list(range(len(v))))
    ctx.images = imgs
    tto, ref = parse_settings("tto,refine@30", 5)
    a = reconstruct_setting(Backend(), ctx, tto)
    b = reconstruct_setting(Backend(), ctx, ref)
    assert a.gaussians is noisy and "refine" in b.timings_s
    assert _psnr_all(b.gaussians, v.cameras, imgs, "V") > _psnr_all(a.gaussians, v.cameras, imgs, "V") + 2.0
