"""The DTU surface metric of ``voxeltto eval`` on generated DTU copies.

The scene is analytic, in DTU world millimetres: a table z = 0 with a Gaussian bump (30 mm high,
sigma 40 mm) ray-cast exactly from 49 cameras on a cap 600 mm away. The ground-truth STL is the
surface sampled on a 0.5 mm grid; ObsMask covers a box inside it; the ground plane keeps what is
3 mm above the table. A stand-in backend puts flat Gaussians on the true surface at the context
views' pixels (as the oracle of test_eval_protocols), in the reader's frame (mm, or IDR's
normalised frame) or, without TTO, in an arbitrary Sim(3) model frame.

Expected values come from the geometry: fused rendered depth samples the surface once per pixel,
so accuracy, completeness and overall must stay under half a pixel footprint at the farthest
evaluated surface point (z_max / f / 2: the mean distance to the nearest sample of a pixel grid is
0.38 of its spacing); lifting the reconstruction by 5 mm along the table normal must move every
distance to between 5 mm times the cosine of the bump's steepest slope and 5 mm plus its
unshifted value.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.geometry import Sim3, quat_to_rotmat, rotmat_to_quat
from voxeltto.data.views import Views
from voxeltto.head.normalize import transform_gaussians
from voxeltto.pipeline import Prediction

SCAN = 24
N_FRAMES, H, W = 49, 72, 96
F = 1.81 * W  # DTU's focal length relative to the image width
BUMP_A, BUMP_S, PLANE_Z = 30.0, 40.0, 3.0
BB = np.array([[-110.0, -110.0, -5.0], [110.0, 110.0, 40.0]])
SCALE_MAT = np.array(
    [[250.0, 0, 0, 5.0], [0, 250.0, 0, -3.0], [0, 0, 250.0, 12.0], [0, 0, 0, 1]]
)  # IDR-style normalised -> world (mm)
C0 = 0.28209479177387814
SETTINGS = "no-tto,tto@0"


def height(x, y):
    return BUMP_A * np.exp(-(x**2 + y**2) / (2 * BUMP_S**2))


def normals(x, y):
    h = height(x, y)
    gx, gy = -x / BUMP_S**2 * h, -y / BUMP_S**2 * h
    n = np.stack([-gx, -gy, np.ones_like(x)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def dtu_cameras() -> Cameras:
    """49 cameras 600 mm from (0, 0, 10) at elevations 50..65 degrees (all rays >= 34 deg)."""
    w2cs = []
    for i in range(N_FRAMES):
        az = math.radians(137.5 * i)
        el = math.radians(50.0 + 15.0 * (i % 7) / 6)
        target = np.array([0.0, 0.0, 10.0])
        c = target + 600.0 * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        z = (target - c) / np.linalg.norm(target - c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, -R @ c
        w2cs.append(w2c)
    K = torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]], dtype=torch.float64)
    return Cameras(torch.tensor(np.stack(w2cs)), K.expand(N_FRAMES, 3, 3).clone(), H, W)


def raycast(cams: Cameras) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W, 3) hit points (mm) and (N, H, W) camera z of the analytic surface (bisection:
    every ray is steeper than the surface, so the crossing is unique)."""
    o, d = cams.rays()
    o, d = o.numpy(), d.numpy()
    lo = (BUMP_A + 1 - o[..., 2]) / d[..., 2]
    hi = -o[..., 2] / d[..., 2]
    for _ in range(60):
        mid = (lo + hi) / 2
        p = o + mid[..., None] * d
        above = p[..., 2] - height(p[..., 0], p[..., 1]) > 0
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    p = o + ((lo + hi) / 2)[..., None] * d
    z = torch.einsum("nij,nhwj->nhwi", cams.R, torch.from_numpy(p)) + cams.t[:, None, None]
    return p, z[..., 2].numpy()


@pytest.fixture(scope="module")
def world():
    cams = dtu_cameras()
    pts, depth = raycast(cams)
    col = 0.5 + 0.4 * np.stack(
        [np.sin(pts[..., 0] / 9), np.cos(pts[..., 1] / 7), np.sin((pts[..., 0] + pts[..., 2]) / 5)], 1
    )
    images = torch.from_numpy(col).float().clamp(0, 1)
    masks = torch.from_numpy(height(pts[..., 0], pts[..., 1]) > PLANE_Z)
    g = np.arange(-150.0, 150.0 + 1e-9, 0.5)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    stl = np.stack([gx, gy, height(gx, gy)], -1).reshape(-1, 3)
    res = 4.0
    obs = np.ones(tuple(int(v) for v in np.ceil((BB[1] - BB[0]) / res) + 1), dtype=bool)
    plane = np.array([0.0, 0.0, 1.0, -PLANE_Z])
    return {
        "cams": cams,
        "pts": pts,
        "depth": depth,
        "images": images,
        "masks": masks,
        "stl": stl,
        "obs": obs,
        "res": res,
        "plane": plane,
    }


def write_scene(world, root: Path, *, masks: bool, cameras_file: str, eval_root: Path | None) -> Path:
    from voxeltto.data.datasets import write_dtu_copy, write_dtu_eval_copy

    views = Views(
        world["images"], world["cams"].to(dtype=torch.float32), names=[f"{i:06d}" for i in range(N_FRAMES)]
    )
    write_dtu_copy(
        views,
        root,
        SCAN,
        masks=world["masks"] if masks else None,
        scale_mat=SCALE_MAT,
        cameras_file=cameras_file,
    )
    if eval_root is not None:
        write_dtu_eval_copy(eval_root, SCAN, world["stl"], world["obs"], BB, world["res"], world["plane"])
    return root


def surface_gaussians(world, idx: list[int]) -> Gaussians:
    """Flat Gaussians on the true surface at every pixel of views ``idx`` (world mm)."""
    p = world["pts"][idx].reshape(-1, 3)
    z = world["depth"][idx].reshape(-1)
    n = normals(p[:, 0], p[:, 1])
    # a frame whose z axis is the normal: the Gaussian is a disc in the tangent plane
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.cross(n, a)
    R = torch.from_numpy(np.stack([a, b, n], -1))
    view_dir = world["cams"].R[idx][:, 2].numpy().repeat(H * W, 0)
    cos = np.abs((n * view_dir).sum(-1)).clip(0.3, 1)
    s = 0.6 * z / F / cos  # about a pixel footprint on the surface
    col = world["images"][idx].permute(0, 2, 3, 1).reshape(-1, 3)
    m = len(p)
    return Gaussians(
        torch.from_numpy(p).float(),
        rotmat_to_quat(R).float(),
        torch.from_numpy(np.stack([s, s, 0.05 * s], -1)).float(),
        torch.full((m,), 0.99),
        ((col - 0.5) / C0)[:, None, :].float(),
    )


def _sim(s: float, R: np.ndarray | torch.Tensor, t) -> Sim3:
    return Sim3(
        torch.tensor(s, dtype=torch.float64),
        torch.as_tensor(R, dtype=torch.float64),
        torch.as_tensor(t, dtype=torch.float64),
    )


def _f32(s: Sim3) -> Sim3:
    return Sim3(s.s.float(), s.R.float(), s.t.float())


class StandIn:
    """optimize: the surface Gaussians in the given cameras' frame (a perfect TTO); predict: the
    same in a Sim(3) model frame with matching cameras (a feed-forward model in its own frame)."""

    name = "stand-in"
    device = "cpu"
    process_res = None  # the views are used at their size
    patch_size = None
    device = "cpu"

    def __init__(self, world, ctx_idx, world_to_given: Sim3, shift_mm=(0.0, 0.0, 0.0)) -> None:
        g = surface_gaussians(world, ctx_idx)
        g = Gaussians(g.means + torch.tensor(shift_mm).float(), g.quats, g.scales, g.opacities, g.sh)
        self.g = transform_gaussians(g, _f32(world_to_given))
        cams = world["cams"][ctx_idx]
        self.cams = Cameras(world_to_given.apply_w2c(cams.w2c.double()), cams.K, H, W)
        self.depth = torch.from_numpy(world["depth"][ctx_idx]).float() * float(world_to_given.s)
        q = torch.tensor([0.9, 0.2, -0.3, 0.25], dtype=torch.float64)
        self.frame = _sim(2.5, quat_to_rotmat(q / q.norm()), [0.3, -1.0, 2.0])  # given -> model

    def predict(self, images):
        f = self.frame
        g = transform_gaussians(self.g, _f32(f))
        cams = Cameras(f.apply_w2c(self.cams.w2c).float(), self.cams.K.float(), H, W)
        return Prediction(g, cams, self.depth * float(f.s), torch.ones_like(self.depth), len(g))

    def optimize(self, images, cameras, steps, *, progress=True):
        return Prediction(self.g, cameras, self.depth, torch.ones_like(self.depth), len(self.g)), [0.0]


CTX = [22, 25, 28]  # the first 3 of the pixelNeRF/RegNeRF context ids, sorted
TEST = [1, 2]


def run(
    world,
    root: Path,
    out: Path,
    *,
    normalized: bool,
    eval_root: Path | None = None,
    shift=(0.0, 0.0, 0.0),
    settings: str = SETTINGS,
):
    from voxeltto.eval.options import EvalOptions
    from voxeltto.eval.runner import run_eval

    to_given = _sim(1.0, np.eye(3), np.zeros(3))
    if normalized:
        inv = np.linalg.inv(SCALE_MAT)
        to_given = _sim(inv[0, 0], np.eye(3), inv[:3, 3])
    opts = EvalOptions(
        dataset="dtu",
        root=str(root),
        settings=settings,
        n_context=3,
        n_test=len(TEST),
        lpips=False,
        figures=False,
        progress=False,
        renderer="V",
        dataset_kwargs={"normalized": normalized},
        dtu_eval_root=None if eval_root is None else str(eval_root),
    )
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        summary = run_eval(opts, out, backend=StandIn(world, CTX, to_given, shift))
    finally:
        torch.set_num_threads(n)
    return summary, json.loads((out / "aggregate.json").read_text())


def footprint(world, idx) -> float:
    """Pixel size (mm) at the farthest surface point the views see."""
    return float(world["depth"][idx].max() / F)


@pytest.fixture(scope="module")
def idr(world, tmp_path_factory):
    """IDR layout (cameras.npz, DTU mm), object masks, evaluation data beside the scenes."""
    root = write_scene(
        world, tmp_path_factory.mktemp("idr"), masks=True, cameras_file="cameras.npz", eval_root=None
    )
    from voxeltto.data.datasets import write_dtu_eval_copy

    write_dtu_eval_copy(root, SCAN, world["stl"], world["obs"], BB, world["res"], world["plane"])
    return root, run(world, root, root.parent / "out_idr", normalized=False)


def _rows(agg):
    return {(r["setting"], r["protocol"]): r for r in agg["rows"]}


def _check_small(world, rows, masked: bool):
    for (setting, proto), r in rows.items():
        idx = CTX if proto == "input" else TEST
        bound = footprint(world, idx) / 2
        for k in ("chamfer_acc", "chamfer_comp", "chamfer_overall"):
            assert r[k] is not None and math.isfinite(r[k]), (setting, proto, k)
        assert r["chamfer_overall"] < bound, (setting, proto, r["chamfer_overall"], bound)
        assert r["chamfer_acc"] < bound and r["chamfer_comp"] < bound, (setting, proto, r)
        assert abs(r["chamfer_overall"] - (r["chamfer_acc"] + r["chamfer_comp"]) / 2) < 1e-12


def test_idr_layout_mm_with_masks(world, idr):
    root, (summary, agg) = idr
    rows = _rows(agg)
    assert set(rows) == {(s, p) for s in ("no-tto", "tto@0") for p in ("input", "test")}
    _check_small(world, rows, masked=True)
    assert summary["surface"]["eval_root"] == str(root / "MVS Data")
    sc = json.loads((root.parent / "out_idr" / "scenes" / "dtu_scan24.json").read_text())
    assert sc["surface"]["available"] and sc["surface"]["scan"] == SCAN
    for st in sc["settings"]:
        for proto, idx in (("input", CTX), ("test", TEST)):
            s = st[proto]["surface"]
            assert s["masked"]
            # the object mask and alpha decide which pixels are fused: every fused pixel is on the
            # bump (mask) and the render covers nearly all of it
            n_obj = int(world["masks"][idx].sum())
            assert 0.9 * n_obj <= s["n_fused"] <= n_obj, (s["n_fused"], n_obj)
    # JSON, CSV and Markdown tell the same numbers
    with open(root.parent / "out_idr" / "aggregate.csv", newline="") as f:
        c = {(r["setting"], r["protocol"]): r for r in csv.DictReader(f)}
    md = (root.parent / "out_idr" / "tables.md").read_text()
    for key, r in rows.items():
        for k in ("chamfer_acc", "chamfer_comp", "chamfer_overall"):
            assert float(c[key][k]) == r[k]
    test_row = next(
        ln
        for ln in md.splitlines()
        if ln.startswith("| VoxelTTO | tto@0 |") and f"{rows[('tto@0', 'input')]['psnr']:.2f}" in ln
    )
    assert test_row.rstrip(" |").endswith(f"{rows[('tto@0', 'input')]['chamfer_overall']:.3f}")
    assert "Overall (mm) ↓" in md and "Surface (DTU Chamfer, mm): official protocol" in md


def test_neus_layout_normalised_no_masks(world, tmp_path):
    """cameras_sphere.npz read in IDR's normalised frame: the fused cloud must go back to mm
    through scale_mat; evaluation data from an explicit --dtu-eval-root."""
    root = write_scene(
        world,
        tmp_path / "neus",
        masks=False,
        cameras_file="cameras_sphere.npz",
        eval_root=tmp_path / "SampleSet",
    )
    # no-tto only: the Sim(3)-aligned path on top of the normalised frame (tto is checked above)
    summary, agg = run(
        world, root, tmp_path / "out", normalized=True, eval_root=tmp_path / "SampleSet", settings="no-tto"
    )
    rows = _rows(agg)
    _check_small(world, rows, masked=False)
    sc = json.loads((tmp_path / "out" / "scenes" / "dtu_scan24.json").read_text())
    assert not sc["settings"][0]["input"]["surface"]["masked"]
    # without masks the table is fused too: more points than the object alone
    n_obj = int(world["masks"][CTX].sum())
    assert sc["settings"][0]["input"]["surface"]["n_fused"] > 2 * n_obj


def test_shift_raises_chamfer_by_the_shift(world, idr, tmp_path):
    """Every reconstructed point moves 5 mm up: its distance to the truth becomes at least 5 mm
    times the cosine of the steepest slope and at most 5 mm plus what it was (triangle
    inequality); the same holds for the ground-truth points' distances to the moved cloud."""
    root, (_, agg) = idr
    base = _rows(agg)
    _, shifted = run(world, root, tmp_path / "out", normalized=False, shift=(0.0, 0.0, 5.0), settings="tto@0")
    rows = _rows(shifted)
    assert set(rows) == {("tto@0", "input"), ("tto@0", "test")}
    slope = BUMP_A / BUMP_S * math.exp(-0.5)  # max |grad h| of the bump
    lower = 5.0 / math.sqrt(1 + slope**2)
    for key, r in rows.items():
        b = base[key]
        for k in ("chamfer_acc", "chamfer_comp", "chamfer_overall"):
            assert lower - 0.05 <= r[k] <= 5.0 + b[k] + 0.05, (key, k, r[k], b[k])
        # raised by about the shift: the unshifted floor is sub-millimetre
        assert 3.5 <= r["chamfer_overall"] - b["chamfer_overall"] <= 5.0, (key, r, b)


def test_cli_missing_evaluation_data_is_na_with_reason(world, tmp_path):
    """``voxeltto eval --dataset dtu`` with the real (tiny, untrained) model and no ObsMask/STL
    anywhere: the surface columns are n/a (JSON null, empty CSV cell), never 0, and the reason is
    written into tables.md and eval.json."""
    from voxeltto.cli.main import main

    root = write_scene(world, tmp_path / "bare", masks=True, cameras_file="cameras.npz", eval_root=None)
    out = tmp_path / "out"
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rc = main(
            [
                "eval",
                "--dataset",
                "dtu",
                "--root",
                str(root),
                "--preset",
                "tiny",
                "--weights",
                "random",
                "--context-views",
                "3",
                "--test-views",
                "1",
                "--settings",
                "no-tto",
                "--no-lpips",
                "--no-figures",
                "--quiet",
                "--out",
                str(out),
            ]
        )
    finally:
        torch.set_num_threads(n)
    assert rc == 0
    agg = json.loads((out / "aggregate.json").read_text())
    summary = json.loads((out / "eval.json").read_text())
    assert {r["protocol"] for r in agg["rows"]} == {"input", "test"}
    for r in agg["rows"]:
        assert r["chamfer_acc"] is None and r["chamfer_comp"] is None and r["chamfer_overall"] is None
        assert r["psnr"] is not None and math.isfinite(r["psnr"])
    assert "no DTU evaluation data" in agg["surface_note"] and "--dtu-eval-root" in agg["surface_note"]
    sc = summary["surface"]["scenes"]["dtu_scan24"]
    assert not sc["available"] and "no DTU evaluation data" in sc["reason"]
    with open(out / "aggregate.csv", newline="") as f:
        assert all(c["chamfer_overall"] == "" for c in csv.DictReader(f))
    md = (out / "tables.md").read_text()
    head = next(ln for ln in md.splitlines() if ln.startswith("| Method |"))
    assert "Overall (mm)" in head
    row = next(ln for ln in md.splitlines() if ln.startswith("| VoxelTTO | no-tto |"))
    assert row.rstrip(" |").endswith("n/a | n/a | n/a")
    assert "Surface (DTU Chamfer, mm): unavailable (no DTU evaluation data" in md


# ------------------------------------------------------------------------------------------------
# the pieces, on hand-made inputs
# ------------------------------------------------------------------------------------------------
def test_fuse_rendered_depth_by_hand():
    from voxeltto.eval.surface import fuse_rendered_depth

    K = torch.tensor([[[10.0, 0, 2.0], [0, 10.0, 1.5], [0, 0, 1]]], dtype=torch.float64)
    w2c = torch.eye(4, dtype=torch.float64)[None].clone()
    w2c[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])  # camera centre at (-1, -2, -3)
    cams = Cameras(w2c, K, 3, 4)
    depth = torch.full((1, 3, 4), 2.0, dtype=torch.float64)
    alpha = torch.full((1, 3, 4), 0.9)
    alpha[0, 0, 0] = 0.4  # below the threshold
    depth[0, 0, 1] = 0.0  # no depth
    mask = torch.ones(1, 3, 4, dtype=torch.bool)
    mask[0, 2, 3] = False
    pts = fuse_rendered_depth(depth, alpha, cams, mask, min_alpha=0.5)
    assert pts.shape == (12 - 3, 3)
    # pixel (x=2, y=1): centre (2.5, 1.5) -> camera ((2.5 - 2) / 10 * 2, 0, 2) -> world minus t
    want = torch.tensor([0.1 - 1.0, 0.0 - 2.0, 2.0 - 3.0], dtype=torch.float64)
    assert torch.isclose(pts, want).all(-1).sum() == 1
    assert fuse_rendered_depth(depth, alpha, cams, None, min_alpha=0.95).shape == (0, 3)
    with pytest.raises(ValueError, match="differ"):
        fuse_rendered_depth(depth, alpha[:, :2], cams)


def test_to_dtu_world_undoes_scale_mat():
    from voxeltto.eval.surface import to_dtu_world

    x_n = np.random.default_rng(0).normal(size=(50, 3))
    w = to_dtu_world(x_n, {"normalized": True, "scale_mat": SCALE_MAT.tolist()})
    h = np.c_[w, np.ones(50)] @ np.linalg.inv(SCALE_MAT).T  # back with the inverse
    np.testing.assert_allclose(h[:, :3], x_n, atol=1e-12)
    np.testing.assert_array_equal(to_dtu_world(x_n, {"normalized": False}), x_n)
    with pytest.raises(ValueError, match="scale_mat"):
        to_dtu_world(x_n, {"normalized": True})


def test_scan_ids_roots_and_missing_scan(world, tmp_path):
    from voxeltto.data.datasets import write_dtu_eval_copy
    from voxeltto.eval.surface import (
        DTUSurface,
        SurfaceUnavailable,
        dtu_scan_id,
        dtu_surface_for_scene,
        find_dtu_eval_root,
    )

    assert dtu_scan_id("dtu_scan24") == 24 and dtu_scan_id("scan110") == 110
    with pytest.raises(ValueError, match="scan number"):
        dtu_scan_id("object")
    write_dtu_eval_copy(
        tmp_path / "SampleSet", SCAN, world["stl"][:100], world["obs"], BB, 4.0, world["plane"]
    )
    (tmp_path / "scenes").mkdir()
    # beside the scenes (the root's parent holds SampleSet/MVS Data), or explicit
    assert find_dtu_eval_root(tmp_path / "scenes") == tmp_path / "SampleSet" / "MVS Data"
    assert find_dtu_eval_root("/nonexistent", tmp_path / "SampleSet") == tmp_path / "SampleSet" / "MVS Data"
    with pytest.raises(ValueError, match="--dtu-eval-root"):
        find_dtu_eval_root(tmp_path / "scenes" / "x" / "y")
    root = find_dtu_eval_root(tmp_path / "scenes")
    ok = dtu_surface_for_scene(root, None, "dtu_scan24")
    assert isinstance(ok, DTUSurface) and ok.mask.obs_mask.shape == world["obs"].shape
    missing = dtu_surface_for_scene(root, None, "dtu_scan37")
    assert isinstance(missing, SurfaceUnavailable) and "stl037_total.ply not found" in missing.reason
    na = missing(torch.ones(1, 2, 2), torch.ones(1, 2, 2), None)
    assert na["chamfer_overall"] is None and na["reason"] == missing.reason


def test_cli_dtu_eval_root_flag(tmp_path, capsys):
    from voxeltto.cli.main import main

    (tmp_path / "dtu").mkdir()
    rc = main(
        [
            "eval",
            "--dataset",
            "dtu",
            "--root",
            str(tmp_path / "dtu"),
            "--preset",
            "tiny",
            "--weights",
            "random",
            "--dtu-eval-root",
            str(tmp_path / "nope"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2 and "--dtu-eval-root" in capsys.readouterr().err
