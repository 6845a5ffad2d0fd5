"""Every dataset reader on a copy written in that dataset's on-disk layout from a procedural scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from voxeltto.data import Views, procedural_views
from voxeltto.data.datasets import (
    DATASETS,
    DL3DV,
    DTU,
    ARKitScenes,
    DTUEvaluation,
    Infinigen,
    Replica,
    ScanNetPP,
    TanksAndTemples,
    decompose_projection,
    get_dataset,
    write_arkitscenes_copy,
    write_dl3dv_copy,
    write_dtu_copy,
    write_dtu_eval_copy,
    write_infinigen_copy,
    write_replica_copy,
    write_scannetpp_copy,
    write_tanks_temples_copy,
)


@pytest.fixture(scope="module")
def views() -> Views:
    v = procedural_views(11, 4, 24, 32, "room", "video")
    v.depths = torch.where(v.depths > 9.0, torch.zeros_like(v.depths), v.depths)  # fit Replica's 16-bit range
    return v


def _close(a, b):
    return torch.allclose(a.double(), b.double(), rtol=1e-6, atol=1e-6)


def _check_cameras(got: Views, ref: Views):
    assert len(got) == len(ref)
    assert _close(got.cameras.w2c, ref.cameras.w2c), (got.cameras.w2c - ref.cameras.w2c).abs().max()
    assert _close(got.cameras.K, ref.cameras.K), (got.cameras.K - ref.cameras.K).abs().max()


def _png(img):
    return (img * 255).round() / 255


def _quantized(d, scale):
    return (d.double() * scale).round() / scale


def test_registry_has_all_seven():
    assert {"scannetpp", "infinigen", "arkitscenes", "dl3dv", "replica", "tanks_temples", "dtu"} <= set(
        DATASETS
    )
    with pytest.raises(ValueError, match="unknown dataset"):
        get_dataset("kitti", ".")


def test_scannetpp_dslr(tmp_path, views):
    write_scannetpp_copy(views, tmp_path, "abc123", n_test=1)
    ds = ScanNetPP(tmp_path)
    assert ds.scenes() == ["abc123"]
    assert ds.frames("abc123") == [f"DSC{i:05d}.JPG" for i in range(1, 5)]  # test frame included, in order
    got = ds.load("abc123")
    _check_cameras(got, views)
    assert _close(got.depths, _quantized(views.depths, 1000.0))
    assert (got.images - views.images).abs().mean() < 0.06  # JPEG of a tiny noisy image
    sub = ds.load("abc123", [3, 1])
    assert sub.names == ["DSC00004.JPG", "DSC00002.JPG"] and _close(
        sub.cameras.w2c, views.cameras.w2c[[3, 1]]
    )
    assert len(ScanNetPP(tmp_path, include_test=False).frames("abc123")) == 3


def test_scannetpp_iphone(tmp_path, views):
    write_scannetpp_copy(views, tmp_path, "abc123", stream="iphone")
    ds = ScanNetPP(tmp_path, stream="iphone")
    got = ds.load("abc123")
    _check_cameras(got, views)
    assert _close(got.depths, _quantized(views.depths, 1000.0))


def test_infinigen(tmp_path, views):
    write_infinigen_copy(views, tmp_path, "seed42")
    ds = Infinigen(tmp_path)
    assert ds.scenes() == ["seed42"] and len(ds.frames("seed42")) == 4
    got = ds.load("seed42")
    _check_cameras(got, views)
    assert torch.equal(got.depths, views.depths)  # float32 .npy at 2x: exact after 2x2 pooling
    assert torch.allclose(got.images, _png(views.images), atol=1e-6)


def test_infinigen_depth_edges_become_invalid(tmp_path, views):
    write_infinigen_copy(views.select([0]), tmp_path, "s")
    p = next((tmp_path / "s" / "frames" / "Depth" / "camera_0").glob("*.npy"))
    d = np.load(p)
    d[0, 0] *= 2.0  # one sub-pixel of the top-left block on another surface
    np.save(p, d)
    got = Infinigen(tmp_path).load("s")
    assert got.depths[0, 0, 0] == 0 and got.depths[0, 0, 1] > 0


def test_arkitscenes(tmp_path, views):
    for three_dod in (True, False):
        root = tmp_path / str(three_dod)
        write_arkitscenes_copy(views, root, "4100", three_dod=three_dod)
        ds = ARKitScenes(root)
        assert ds.scenes() == ["Training/4100"]
        got = ds.load("Training/4100")
        _check_cameras(got, views)
        assert _close(got.depths, _quantized(views.depths, 1000.0))
        assert torch.allclose(got.images, _png(views.images), atol=1e-6)
    strict = ARKitScenes(tmp_path / "True", max_dt=0.001)  # the copy's poses are 4 ms off the frames
    with pytest.raises(ValueError, match="no pose within"):
        strict.load("Training/4100")


def test_dl3dv(tmp_path, views):
    write_dl3dv_copy(views, tmp_path, "hash1", downscale=4)
    write_dl3dv_copy(views, tmp_path / "1K", "hash2", downscale=4, benchmark_layout=True)
    ds = DL3DV(tmp_path)
    assert ds.scenes() == ["1K/hash2", "hash1"]
    for s in ds.scenes():
        got = ds.load(s)
        _check_cameras(got, views)  # intrinsics given at 4x resolution, rescaled to images_4
        assert got.depths is None and got.meta["image_folder"] == "images_4"
    assert ds.load("hash1", [2]).names == ["frame_00003.png"]


def test_dl3dv_distortion_is_undistorted(tmp_path, views):
    write_dl3dv_copy(views, tmp_path, "h", dist={"k1": -0.05, "k2": 0.0, "p1": 0.0, "p2": 0.0})
    got = DL3DV(tmp_path).load("h")
    _check_cameras(got, views)
    assert (got.images - _png(views.images)).abs().mean() > 1e-3  # resampled


def test_replica(tmp_path, views):
    write_replica_copy(views, tmp_path, "office0")
    ds = Replica(tmp_path)
    assert ds.scenes() == ["office0"]
    got = ds.load("office0")
    _check_cameras(got, views)
    assert _close(got.depths, _quantized(views.depths, 6553.5))
    assert got.meta["depth_scale"] == 6553.5


def test_replica_principal_point_convention(tmp_path, views):
    write_replica_copy(views, tmp_path, "room0")
    import json

    cam = json.loads((tmp_path / "cam_params.json").read_text())["camera"]
    assert cam["cx"] == pytest.approx(float(views.cameras.K[0, 0, 2]) - 0.5, abs=1e-5)


def test_tanks_and_temples(tmp_path, views):
    write_tanks_temples_copy(views, tmp_path, "truck", n_points=50)
    ds = TanksAndTemples(tmp_path)
    got = ds.load("truck")
    _check_cameras(got, views)
    assert got.meta["test_indices"] == [0]
    pts = ds.points("truck")
    assert len(pts) == 50
    # every sparse point projects inside some view in front of it
    uv, z = views.cameras.project(torch.from_numpy(pts.xyz).float())
    assert bool(((z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= 32)).any(0).all())


def test_dtu(tmp_path, views):
    masks = views.depths > 3.0
    sm = np.diag([50.0, 50.0, 50.0, 1.0])
    sm[:3, 3] = [1.0, -2.0, 3.0]
    write_dtu_copy(views, tmp_path, 24, masks=masks, scale_mat=sm)
    ds = DTU(tmp_path)
    assert ds.scenes() == ["dtu_scan24"]
    got = ds.load("dtu_scan24")
    _check_cameras(got, views)
    assert torch.equal(got.masks, masks)
    # normalised: the same cameras seen from the scale_mat frame (x_world = S x_norm)
    n = DTU(tmp_path, normalized=True).load("dtu_scan24")
    pts_n = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 0.05
    pts_w = pts_n * 50.0 + torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    uv_n, z = n.cameras.to(dtype=torch.float64).project(pts_n)
    uv_w, _ = views.cameras.to(dtype=torch.float64).project(pts_w)
    front = z > 0.01  # normalised units: 0.5 m in front (near z = 0 projections blow up)
    assert bool(front.any()) and torch.allclose(uv_n[front], uv_w[front], rtol=1e-5, atol=1e-3)


def test_decompose_projection_inverts_composition():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    t = rng.normal(size=3)
    K = np.array([[500.0, 0.3, 320.0], [0, 480.0, 240.0], [0, 0, 1]])
    P = -2.5 * K @ np.c_[R, t]
    K2, w2c = decompose_projection(P)
    np.testing.assert_allclose(K2, K, atol=1e-8)
    np.testing.assert_allclose(w2c[:3, :3], R, atol=1e-10)
    np.testing.assert_allclose(w2c[:3, 3], t, atol=1e-10)


def test_dtu_evaluation_layout(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-100, 100, size=(30, 3)).astype(np.float32).astype(np.float64)
    obs = rng.uniform(size=(4, 5, 6)) > 0.5
    bb = np.array([[-100.0, -100, -100], [100, 100, 100]])
    write_dtu_eval_copy(tmp_path / "SampleSet", 24, pts, obs, bb, 0.2, np.array([0.1, 0.2, 0.97, -5.0]))
    data = DTUEvaluation(tmp_path).load(24)
    np.testing.assert_array_equal(data["points"], pts)
    np.testing.assert_array_equal(data["obs_mask"], obs)
    np.testing.assert_array_equal(data["bb"], bb)
    assert data["res"] == 0.2 and data["plane"].tolist() == [0.1, 0.2, 0.97, -5.0]
    with pytest.raises(ValueError, match="not found"):
        DTUEvaluation(tmp_path).load(37)


def test_missing_scene_and_bad_indices(tmp_path, views):
    write_replica_copy(views, tmp_path, "room0")
    ds = Replica(tmp_path)
    with pytest.raises(ValueError, match="no scene"):
        ds.load("room9")
    with pytest.raises(ValueError, match="out of range"):
        ds.load("room0", [7])
    with pytest.raises(ValueError, match="not a folder"):
        Replica(tmp_path / "nope")


def test_scannetpp_iphone_rgb_larger_than_depth(tmp_path, views):
    # real iPhone RGB is 1920x1440 with intrinsics for it, depth 256x192: views come at depth size
    import json

    from voxeltto.io.images import save_image

    write_scannetpp_copy(views, tmp_path, "s", stream="iphone")
    base = tmp_path / "data" / "s" / "iphone"
    meta = json.loads((base / "pose_intrinsic_imu.json").read_text())
    for i, (name, rec) in enumerate(sorted(meta.items())):
        big = torch.nn.functional.interpolate(views.images[i : i + 1], scale_factor=2, mode="bilinear")[0]
        save_image(base / "rgb" / f"{name}.jpg", big)
        K = np.array(rec["intrinsic"])
        rec["intrinsic"] = (np.diag([2.0, 2.0, 1.0]) @ K).tolist()
    (base / "pose_intrinsic_imu.json").write_text(json.dumps(meta))
    got = ScanNetPP(tmp_path, stream="iphone").load("s")
    assert got.images.shape[-2:] == (24, 32)
    _check_cameras(got, views)
