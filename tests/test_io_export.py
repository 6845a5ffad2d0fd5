"""Exports: .splat (decoded record by record), .glb (parsed against the glTF 2.0 rules), cameras.json."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
import torch

from voxeltto.core.cameras import Cameras, intrinsics_matrix
from voxeltto.core.gaussians import Gaussians
from voxeltto.core.geometry import make_w2c, quat_to_rotmat
from voxeltto.io.cameras_json import read_camera_views, read_cameras_json, write_cameras_json
from voxeltto.io.glb import glb_points_bytes, read_glb_points, write_glb_gaussians, write_glb_points
from voxeltto.io.splat import read_splat, write_splat

C0 = 0.28209479177387814


def _gaussians(n: int = 20, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        scales=torch.rand(n, 3, generator=g) * 0.1 + 0.01,
        opacities=torch.rand(n, generator=g),
        sh=torch.randn(n, 4, 3, generator=g) * 0.5,
    )


# ------------------------------------------------------------------------------------------ splat
def test_splat_records_decode_by_hand(tmp_path):
    g = _gaussians()
    path = write_splat(tmp_path / "scene.splat", g)
    data = path.read_bytes()
    assert len(data) == 32 * len(g)
    imp = (g.scales.double().prod(1) * g.opacities.double()).numpy()
    order = np.argsort(-imp, kind="stable")
    for r, i in enumerate(order):
        rec = data[32 * r: 32 * (r + 1)]
        pos = struct.unpack("<3f", rec[0:12])
        scl = struct.unpack("<3f", rec[12:24])
        rgba = struct.unpack("4B", rec[24:28])
        rot = struct.unpack("4B", rec[28:32])
        assert pos == tuple(g.means[i].tolist())
        assert scl == tuple(g.scales[i].tolist())
        col = 0.5 + C0 * g.sh[i, 0].double().numpy()
        want = np.clip(np.rint(np.append(col, float(g.opacities[i])) * 255), 0, 255)
        assert rgba == tuple(int(v) for v in want)
        q = g.quats[i].double().numpy()
        q = q / np.linalg.norm(q)
        assert rot == tuple(int(v) for v in np.clip(np.rint(q * 128 + 128), 0, 255))
    # the reader inverts within the 8-bit quantisation
    back = read_splat(path)
    torch.testing.assert_close(back.means, g.means[order])
    torch.testing.assert_close(back.opacities, g.opacities[order], atol=0.5 / 255 + 1e-6, rtol=0)
    qn = g.quats[order] / g.quats[order].norm(dim=1, keepdim=True)
    assert float((back.quats - qn).abs().max()) <= 0.5 / 128 + 1e-6
    assert back.sh_degree == 0
    (tmp_path / "bad.splat").write_bytes(data[:-3])
    with pytest.raises(ValueError, match="32-byte"):
        read_splat(tmp_path / "bad.splat")


def test_splat_unsorted_and_validation(tmp_path):
    g = _gaussians(5)
    data = write_splat(tmp_path / "u.splat", g, sort=False).read_bytes()
    assert struct.unpack("<3f", data[32:44]) == tuple(g.means[1].tolist())
    g.opacities[0] = 2.0
    with pytest.raises(ValueError, match="opacities"):
        write_splat(tmp_path / "v.splat", g)
    assert not (tmp_path / "v.splat").exists()


# -------------------------------------------------------------------------------------------- glb
def _parse_glb(data: bytes):
    """Independent GLB parse with the glTF 2.0 container rules checked as we go."""
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    js = data[20: 20 + jlen]
    doc = json.loads(js.decode("utf-8"))  # trailing padding is spaces: still valid JSON
    assert js.rstrip(b" ") == js[: len(js.rstrip(b" "))]
    off = 20 + jlen
    blen, btype = struct.unpack_from("<II", data, off)
    assert btype == 0x004E4942 and blen % 4 == 0 and off + 8 + blen == len(data)
    return doc, data[off + 8:]


def test_glb_is_valid_gltf_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(37, 3)).astype(np.float32)
    cols = rng.uniform(size=(37, 3))
    path = write_glb_points(tmp_path / "pts.glb", pts, cols)
    doc, blob = _parse_glb(path.read_bytes())
    assert doc["asset"]["version"] == "2.0"
    assert doc["scenes"][doc["scene"]]["nodes"] == [0] and doc["nodes"][0]["mesh"] == 0
    prim = doc["meshes"][0]["primitives"][0]
    assert prim["mode"] == 0  # POINTS
    assert doc["buffers"][0]["byteLength"] <= len(blob) and "uri" not in doc["buffers"][0]
    sizes = {5126: 4, 5121: 1}
    widths = {"VEC3": 3, "VEC4": 4}
    for name, ai in prim["attributes"].items():
        acc = doc["accessors"][ai]
        view = doc["bufferViews"][acc["bufferView"]]
        elem = sizes[acc["componentType"]] * widths[acc["type"]]
        assert elem % 4 == 0, f"{name} elements must be 4-byte aligned"
        assert view["byteOffset"] % 4 == 0 and view["target"] == 34962
        assert view["byteLength"] == acc["count"] * elem
        assert view["byteOffset"] + view["byteLength"] <= doc["buffers"][0]["byteLength"]
        assert acc["count"] == 37
    pos_acc = doc["accessors"][prim["attributes"]["POSITION"]]
    assert pos_acc["componentType"] == 5126 and pos_acc["type"] == "VEC3"
    col_acc = doc["accessors"][prim["attributes"]["COLOR_0"]]
    assert col_acc["componentType"] == 5121 and col_acc["normalized"] is True and col_acc["type"] == "VEC4"
    # positions are the OpenCV points with y and z flipped; min / max are exact
    v = doc["bufferViews"][pos_acc["bufferView"]]
    stored = np.frombuffer(blob, "<f4", count=37 * 3, offset=v["byteOffset"]).reshape(37, 3)
    np.testing.assert_array_equal(stored, pts * np.array([1, -1, -1], np.float32))
    assert pos_acc["min"] == stored.min(0).tolist() and pos_acc["max"] == stored.max(0).tolist()
    vc = doc["bufferViews"][col_acc["bufferView"]]
    rgba = np.frombuffer(blob, np.uint8, count=37 * 4, offset=vc["byteOffset"]).reshape(37, 4)
    np.testing.assert_array_equal(rgba[:, :3], np.rint(cols * 255).astype(np.uint8))
    assert (rgba[:, 3] == 255).all()
    p2, c2 = read_glb_points(path)
    np.testing.assert_array_equal(p2, pts)
    np.testing.assert_array_equal(c2, rgba)


def test_glb_from_gaussians_and_errors(tmp_path):
    g = _gaussians(10)
    path = write_glb_gaussians(tmp_path / "g.glb", g, min_opacity=0.5, opencv_to_gltf=False)
    pts, cols = read_glb_points(path, opencv_to_gltf=False)
    keep = g.opacities >= 0.5
    np.testing.assert_array_equal(pts, g.means[keep].numpy())
    want = np.clip(0.5 + C0 * g.sh[keep, 0].double().numpy(), 0, 1)
    np.testing.assert_array_equal(cols[:, :3], np.rint(want * 255).astype(np.uint8))
    with pytest.raises(ValueError, match="empty"):
        glb_points_bytes(np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        glb_points_bytes(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        glb_points_bytes(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="colors"):
        glb_points_bytes(np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="nothing to export"):
        write_glb_gaussians(tmp_path / "none.glb", g, min_opacity=2.0)
    (tmp_path / "x.glb").write_bytes(b"glTF" + b"\0" * 30)
    with pytest.raises(ValueError, match="glTF 2.0"):
        read_glb_points(tmp_path / "x.glb")


# ----------------------------------------------------------------------------------- cameras.json
def _cameras(n: int = 3, dtype=torch.float64) -> Cameras:
    g = torch.Generator().manual_seed(4)
    R = quat_to_rotmat(torch.randn(n, 4, generator=g, dtype=torch.float64))
    t = torch.randn(n, 3, generator=g, dtype=torch.float64)
    K = intrinsics_matrix(torch.tensor([50.0, 51.5, 49.25]), torch.tensor([50.0, 52.0, 48.0]),
                          torch.tensor([32.0, 31.5, 32.25]), torch.tensor([24.0, 24.5, 23.75])).double()
    return Cameras(make_w2c(R, t), K[:n], 48, 64).to(dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cameras_json_round_trip_exact(tmp_path, dtype):
    cams = _cameras(dtype=dtype)
    names = ["images/a.png", "images/b.png", "/abs/c.png"]
    path = write_cameras_json(tmp_path / "cameras.json", cams, names, extra={"source": "test"})
    doc = json.loads(path.read_text())
    assert doc["format"] == "voxeltto-cameras" and doc["source"] == "test"
    assert doc["frames"][1]["width"] == 64 and doc["frames"][1]["height"] == 48
    assert doc["frames"][2]["K"][0][0] == 49.25 and doc["frames"][0]["w2c"][3] == [0, 0, 0, 1]
    back = read_cameras_json(path, dtype=dtype)
    assert torch.equal(back.cameras.w2c, cams.w2c) and torch.equal(back.cameras.K, cams.K)
    assert (back.cameras.height, back.cameras.width) == (48, 64)
    assert back.file_paths == names
    assert back.resolve() == [tmp_path / "images/a.png", tmp_path / "images/b.png",
                              tmp_path / "/abs/c.png"]


def _frame(**over):
    fr = {"file_path": "a.png", "width": 64, "height": 48,
          "w2c": [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]],
          "K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]]}
    fr.update(over)
    return fr


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        ([_frame(w2c=[[1, 0, 0, math.nan], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]])], "NaN"),
        ([_frame(w2c=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]])], "not orthonormal"),
        ([_frame(w2c=[[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]])], "reflection"),
        ([_frame(w2c=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 1, 1]])], "last row"),
        ([_frame(w2c=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])], "4x4"),
        ([_frame(K=[[-5, 0, 32], [0, 50, 24], [0, 0, 1]])], "focal"),
        ([_frame(K=[[50, 0, 32], [0, 50, 24], [0, 1, 1]])], "fx, s, cx"),
        ([_frame(width=0)], "positive integer"),
        ([_frame(height="48")], "positive integer"),
        ([_frame(file_path="")], "file_path"),
        ([_frame(), _frame()], "repeats frame 0"),
        ([{"file_path": "a.png", "width": 4, "height": 4, "c2w": [], "K": []}], "world-to-camera"),
        ([], "non-empty"),
    ],
)
def test_cameras_json_validation(tmp_path, frames, match):
    p = tmp_path / "cameras.json"
    p.write_text(json.dumps({"format": "voxeltto-cameras", "version": 1, "frames": frames}))
    with pytest.raises(ValueError, match=match) as e:
        read_cameras_json(p)
    assert str(p) in str(e.value)


def test_cameras_json_file_level_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_cameras_json(tmp_path / "nope.json")
    p = tmp_path / "c.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_cameras_json(p)
    p.write_text(json.dumps({"frames": [{"file_path": "x.png", "transform_matrix": []}]}))
    with pytest.raises(ValueError, match="transforms.json"):
        read_cameras_json(p)
    p.write_text(json.dumps({"format": "voxeltto-cameras", "version": 7, "frames": [_frame()]}))
    with pytest.raises(ValueError, match="newer"):
        read_cameras_json(p)
    # mixed sizes: per-view reader works, the Cameras reader says why it cannot
    p.write_text(json.dumps({"frames": [_frame(), _frame(file_path="b.png", width=32)]}))
    views = read_camera_views(p)
    assert [v.width for v in views] == [64, 32] and views[0].K.dtype == torch.float64
    with pytest.raises(ValueError, match="different image sizes"):
        read_cameras_json(p)
    with pytest.raises(ValueError, match="file paths"):
        write_cameras_json(tmp_path / "w.json", _cameras(), ["a.png"])
    assert not (tmp_path / "w.json").exists()


def test_glb_loads_with_pygltflib(tmp_path):
    pygltflib = pytest.importorskip("pygltflib")
    pts = np.random.default_rng(5).normal(size=(11, 3)).astype(np.float32)
    path = write_glb_points(tmp_path / "p.glb", pts, opencv_to_gltf=False)
    gl = pygltflib.GLTF2().load_binary(str(path))
    assert gl.asset.version == "2.0"
    prim = gl.meshes[0].primitives[0]
    assert prim.mode == pygltflib.POINTS
    acc = gl.accessors[prim.attributes.POSITION]
    assert acc.count == 11 and acc.type == pygltflib.VEC3 and acc.componentType == pygltflib.FLOAT
    view = gl.bufferViews[acc.bufferView]
    blob = gl.binary_blob()
    got = np.frombuffer(blob[view.byteOffset: view.byteOffset + view.byteLength], "<f4").reshape(11, 3)
    np.testing.assert_array_equal(got, pts)
    assert gl.accessors[prim.attributes.COLOR_0].normalized is True
