"""3DGS PLY: reference layout decoded independently, exact round trips, atomic writes, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from voxeltto.core.gaussians import Gaussians
from voxeltto.io import ply as ply_mod
from voxeltto.io.ply import ply_property_names, read_ply, read_ply_raw, write_ply


def _gaussians(n: int, degree: int, seed: int = 0, dtype=torch.float32) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    return Gaussians(
        means=torch.randn(n, 3, generator=g, dtype=dtype) * 3,
        quats=torch.randn(n, 4, generator=g, dtype=dtype),  # not unit: stored as given
        scales=torch.exp(torch.randn(n, 3, generator=g, dtype=dtype) * 2 - 4),
        opacities=torch.sigmoid(torch.randn(n, generator=g, dtype=dtype) * 4),
        sh=torch.randn(n, k, 3, generator=g, dtype=dtype),
    )


def test_property_layout_is_the_reference_one():
    # written out by hand from graphdeco-inria's construct_list_of_attributes for degree 1
    ref = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + \
        [f"f_rest_{i}" for i in range(9)] + ["opacity", "scale_0", "scale_1", "scale_2",
                                             "rot_0", "rot_1", "rot_2", "rot_3"]
    assert ply_property_names(1) == ref
    assert len(ply_property_names(3)) == 3 + 3 + 3 + 45 + 1 + 3 + 4 == 62
    assert len(ply_property_names(0)) == 17


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_written_file_decodes_independently(tmp_path, degree):
    g = _gaussians(50, degree, seed=degree)
    path = write_ply(tmp_path / "scene.ply", g)
    raw = path.read_bytes()
    # header, parsed by hand
    header = raw[: raw.index(b"end_header\n") + len(b"end_header\n")].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    assert "element vertex 50" in header
    props = [ln.split() for ln in header if ln.startswith("property")]
    assert all(p[1] == "float" for p in props)
    names = [p[2] for p in props]
    assert names == ply_property_names(degree)
    # body, decoded with numpy only
    body = np.frombuffer(raw[len("\n".join(header)) + 1:], dtype="<f4").reshape(50, len(names))
    col = {nm: body[:, i].astype(np.float64) for i, nm in enumerate(names)}
    np.testing.assert_array_equal(np.stack([col["x"], col["y"], col["z"]], 1), g.means.numpy())
    np.testing.assert_array_equal(np.stack([col["nx"], col["ny"], col["nz"]], 1), 0)
    sh = g.sh.double().numpy()
    k = (degree + 1) ** 2
    for c in range(3):
        np.testing.assert_array_equal(col[f"f_dc_{c}"], sh[:, 0, c].astype(np.float32))
        for j in range(1, k):  # channel-major: all R, then all G, then all B
            got = col[f"f_rest_{c * (k - 1) + j - 1}"]
            np.testing.assert_array_equal(got, sh[:, j, c].astype(np.float32))
    # activations: sigmoid(opacity) and exp(scale) give back the activated values
    np.testing.assert_allclose(1 / (1 + np.exp(-col["opacity"])), g.opacities.double().numpy(), rtol=2e-6)
    np.testing.assert_allclose(np.exp(np.stack([col[f"scale_{i}"] for i in range(3)], 1)),
                               g.scales.double().numpy(), rtol=2e-6)
    np.testing.assert_array_equal(np.stack([col[f"rot_{i}"] for i in range(4)], 1), g.quats.numpy())
    # and plyfile reads it the same way
    v = PlyData.read(str(path))["vertex"]
    np.testing.assert_array_equal(np.asarray(v["opacity"]), body[:, names.index("opacity")])


@pytest.mark.parametrize("degree", [0, 2, 3])
def test_round_trip(tmp_path, degree):
    g = _gaussians(64, degree, seed=10 + degree)
    p1 = write_ply(tmp_path / "a.ply", g)
    back = read_ply(p1)
    assert back.sh_degree == degree and back.dtype == torch.float32
    # stored as is: bit-exact
    for name in ("means", "quats", "sh"):
        assert torch.equal(getattr(back, name), getattr(g, name)), name
    # through logit / log in float32: float32 rounding only
    torch.testing.assert_close(back.opacities, g.opacities, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(back.scales, g.scales, rtol=1e-6, atol=0)
    # float64 read -> write reproduces the file byte for byte
    p2 = write_ply(tmp_path / "b.ply", read_ply(p1, dtype=torch.float64))
    assert p1.read_bytes() == p2.read_bytes()
    # raw values are the file's
    raw = read_ply_raw(p1)
    assert set(raw) == set(ply_property_names(degree))


def test_reads_a_reference_style_file(tmp_path):
    # a file built the way the reference save_ply builds it (features (N, K, 3) -> transpose(1, 2))
    n, k = 7, 4
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    feats = rng.normal(size=(n, k, 3)).astype(np.float32)
    f_dc = feats[:, :1].transpose(0, 2, 1).reshape(n, -1)
    f_rest = feats[:, 1:].transpose(0, 2, 1).reshape(n, -1)
    logit = rng.normal(size=(n, 1)).astype(np.float32)
    log_s = rng.normal(size=(n, 3)).astype(np.float32)
    rot = rng.normal(size=(n, 4)).astype(np.float32)
    attrs = np.concatenate([xyz, np.zeros_like(xyz), f_dc, f_rest, logit, log_s, rot], axis=1)
    names = ply_property_names(1)
    el = np.empty(n, dtype=[(nm, "f4") for nm in names])
    el[:] = list(map(tuple, attrs))
    PlyData([PlyElement.describe(el, "vertex")]).write(str(tmp_path / "ref.ply"))
    g = read_ply(tmp_path / "ref.ply", dtype=torch.float64)
    np.testing.assert_array_equal(g.sh.numpy(), feats.astype(np.float64))
    np.testing.assert_allclose(g.opacities.numpy(), 1 / (1 + np.exp(-logit[:, 0].astype(np.float64))))
    np.testing.assert_allclose(g.scales.numpy(), np.exp(log_s.astype(np.float64)))
    # a file without normals (some exporters drop them) reads too
    keep = [nm for nm in names if nm not in ("nx", "ny", "nz")]
    el2 = np.empty(n, dtype=[(nm, "f4") for nm in keep])
    for nm in keep:
        el2[nm] = el[nm]
    PlyData([PlyElement.describe(el2, "vertex")]).write(str(tmp_path / "nonormals.ply"))
    assert torch.equal(read_ply(tmp_path / "nonormals.ply", dtype=torch.float64).sh, g.sh)


def test_float64_round_trip_is_exact_over_the_logit_range(tmp_path):
    n = 20_000
    g = _gaussians(n, 0, seed=3, dtype=torch.float64)
    logit = torch.linspace(-22.0, 22.0, n, dtype=torch.float64).float().double()
    g.opacities[:] = torch.sigmoid(logit)
    g.scales[:] = torch.exp(torch.linspace(-40.0, 10.0, 3 * n, dtype=torch.float64).reshape(n, 3))
    p1 = write_ply(tmp_path / "a.ply", g)
    raw = read_ply_raw(p1)
    np.testing.assert_array_equal(raw["opacity"], logit.numpy())
    p2 = write_ply(tmp_path / "b.ply", read_ply(p1, dtype=torch.float64))
    assert p1.read_bytes() == p2.read_bytes()


def test_extreme_values_stay_finite(tmp_path):
    g = _gaussians(4, 0)
    g.opacities[:] = torch.tensor([0.0, 1.0, 0.5, 1e-9])
    g.scales[0] = 0.0
    p = write_ply(tmp_path / "x.ply", g)
    raw = read_ply_raw(p)
    assert all(np.isfinite(v).all() for v in raw.values())
    back = read_ply(p)
    assert float(back.opacities[1]) > 0.999999 and float(back.opacities[0]) < 1e-6


def test_atomic_write_keeps_old_file(tmp_path, monkeypatch):
    path = write_ply(tmp_path / "scene.ply", _gaussians(5, 0))
    before = path.read_bytes()

    def broken_write(self, stream):
        with open(stream, "wb") as f:
            f.write(b"ply\nhalf")
        raise OSError("disk full")

    monkeypatch.setattr(ply_mod.PlyData, "write", broken_write)
    with pytest.raises(OSError, match="disk full"):
        write_ply(path, _gaussians(9, 1))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.ply"]
    monkeypatch.undo()
    with pytest.raises(ValueError, match="non-finite"):
        bad = _gaussians(3, 0)
        bad.means[0, 0] = float("nan")
        write_ply(tmp_path / "nan.ply", bad)
    assert not (tmp_path / "nan.ply").exists()
    neg = _gaussians(3, 0)
    neg.scales[1, 2] = -0.1
    with pytest.raises(ValueError, match="cannot write .*non-negative"):
        write_ply(tmp_path / "neg.ply", neg)


def test_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_ply(tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_bytes(b"not a ply at all")
    with pytest.raises(ValueError, match="not a readable PLY"):
        read_ply(tmp_path / "junk.ply")
    pts = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(pts, "vertex")]).write(str(tmp_path / "points.ply"))
    with pytest.raises(ValueError, match="missing properties"):
        read_ply(tmp_path / "points.ply")
    names = ply_property_names(0) + ["f_rest_0", "f_rest_1"]
    el = np.zeros(2, dtype=[(nm, "f4") for nm in names])
    PlyData([PlyElement.describe(el, "vertex")]).write(str(tmp_path / "rest.ply"))
    with pytest.raises(ValueError, match="f_rest"):
        read_ply(tmp_path / "rest.ply")
    el = np.zeros(2, dtype=[(nm, "f4") for nm in ply_property_names(0)])
    el["scale_1"][1] = np.nan
    PlyData([PlyElement.describe(el, "vertex")]).write(str(tmp_path / "nan.ply"))
    with pytest.raises(ValueError, match="non-finite scales"):
        read_ply(tmp_path / "nan.ply")
