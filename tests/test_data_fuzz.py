"""Fuzz-style: corrupted files and malformed transforms/COLMAP/dataset files end in a clear
ValueError naming the problem -- never another exception, never a silent half-result."""

from __future__ import annotations

import json
import shutil
import zlib

import numpy as np
import pytest
import torch

from voxeltto.data import load_input, procedural_views
from voxeltto.data.datasets import (
    DTU,
    ARKitScenes,
    Infinigen,
    Replica,
    write_arkitscenes_copy,
    write_dtu_copy,
    write_infinigen_copy,
    write_replica_copy,
)
from voxeltto.io.colmap import cameras_to_model, model_to_cameras, read_model, write_model
from voxeltto.io.images import load_image, save_image
from voxeltto.io.nerfstudio import read_transforms, write_transforms

N_CASES = 60


def _only_value_error(fn):
    """Run fn; success or ValueError are fine, anything else fails the test."""
    try:
        fn()
        return "ok"
    except ValueError as e:
        assert str(e), "empty error message"
        return "error"


@pytest.fixture(scope="module")
def views():
    return procedural_views(31, 2, 12, 16, "object", "orbit")


@pytest.fixture(scope="module")
def colmap_dirs(tmp_path_factory, views):
    root = tmp_path_factory.mktemp("colmap")
    m = cameras_to_model(views.cameras, ["a.png", "b.png"])
    write_model(m, root / "bin", binary=True)
    write_model(m, root / "txt", binary=False)
    return root


def _read_and_convert(d):
    m = read_model(d)
    model_to_cameras(m)


@pytest.mark.parametrize("fname", ["cameras.bin", "images.bin", "points3D.bin"])
def test_corrupted_colmap_binary(tmp_path, colmap_dirs, fname):
    rng = np.random.default_rng(zlib.crc32(fname.encode()))  # stable across processes, unlike hash()
    good = (colmap_dirs / "bin" / fname).read_bytes()
    outcomes = []
    for case in range(N_CASES):
        d = tmp_path / str(case)
        shutil.copytree(colmap_dirs / "bin", d)
        data = bytearray(good)
        mode = case % 3
        if mode == 0 and len(data) > 1:  # truncate
            data = data[: int(rng.integers(0, len(data)))]
        elif mode == 1:  # flip random bytes
            for _ in range(int(rng.integers(1, 6))):
                data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
        else:  # append junk
            data += bytes(rng.integers(0, 256, size=int(rng.integers(1, 40))).astype(np.uint8))
        (d / fname).write_bytes(bytes(data))
        outcomes.append(_only_value_error(lambda d=d: _read_and_convert(d)))
    assert "error" in outcomes  # truncations and trailing junk must be detected


@pytest.mark.parametrize("fname", ["cameras.txt", "images.txt", "points3D.txt"])
def test_malformed_colmap_text(tmp_path, colmap_dirs, fname):
    rng = np.random.default_rng(len(fname))
    good = (colmap_dirs / "txt" / fname).read_text().splitlines()
    junk = ["nan", "inf", "abc", "1e999", "-1", "0", "1.5", "", "PINHOLE", "OPENCV_FISHEYE", "9" * 30]
    outcomes = []
    for case in range(N_CASES):
        d = tmp_path / str(case)
        shutil.copytree(colmap_dirs / "txt", d)
        lines = list(good)
        data_rows = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")]
        if not data_rows:
            lines.append("1 2 3")
            data_rows = [len(lines) - 1]
        r = data_rows[int(rng.integers(0, len(data_rows)))]
        tok = lines[r].split()
        op = case % 3
        if op == 0 and tok:
            tok[int(rng.integers(0, len(tok)))] = str(rng.choice(junk))
        elif op == 1 and tok:
            del tok[int(rng.integers(0, len(tok))) :]
        else:
            tok.insert(int(rng.integers(0, len(tok) + 1)), str(rng.choice(junk)))
        lines[r] = " ".join(tok)
        (d / fname).write_text("\n".join(lines) + "\n")
        outcomes.append(_only_value_error(lambda d=d: _read_and_convert(d)))
    assert "error" in outcomes


def test_non_utf8_and_missing_colmap_files(tmp_path, colmap_dirs):
    shutil.copytree(colmap_dirs / "txt", tmp_path / "a")
    (tmp_path / "a" / "images.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="images.txt"):
        read_model(tmp_path / "a")
    shutil.copytree(colmap_dirs / "bin", tmp_path / "b")
    (tmp_path / "b" / "images.bin").unlink()
    with pytest.raises(ValueError, match="no images"):
        read_model(tmp_path / "b")


_BAD_VALUES = [
    None,
    "x",
    [],
    {},
    [1, 2],
    [[1, 2, 3]],
    float("nan"),
    float("inf"),
    -5,
    0,
    True,
    [[None] * 4] * 4,
    [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]],
    [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]],
    [[1, 0, 0], [0, 1]],
    "NaN",
]


def test_malformed_transforms_json(tmp_path, views):
    save_image(tmp_path / "a.png", views.images[0])
    save_image(tmp_path / "b.png", views.images[1])
    write_transforms(tmp_path / "transforms.json", views.cameras, ["a.png", "b.png"])
    good = json.loads((tmp_path / "transforms.json").read_text())
    rng = np.random.default_rng(0)
    keys_top = ["fl_x", "fl_y", "cx", "cy", "w", "h", "camera_model", "frames", "k1", "p2"]
    keys_frame = ["file_path", "transform_matrix", "fl_x", "depth_file_path"]
    outcomes = []
    for case in range(2 * N_CASES):
        data = json.loads(json.dumps(good))
        if case % 2 == 0:
            data[str(rng.choice(keys_top))] = _BAD_VALUES[int(rng.integers(0, len(_BAD_VALUES)))]
        else:
            fr = data["frames"][int(rng.integers(0, 2))]
            k = str(rng.choice(keys_frame))
            if rng.uniform() < 0.2:
                fr.pop(k, None)
            else:
                fr[k] = _BAD_VALUES[int(rng.integers(0, len(_BAD_VALUES)))]
        (tmp_path / "t.json").write_text(json.dumps(data))
        outcomes.append(_only_value_error(lambda: load_input(tmp_path, tmp_path / "t.json")))
    assert outcomes.count("error") > len(outcomes) // 2
    for text in ["", "{", "[1, 2]", '{"frames": 3}', '{"frames": []}', "\x00\x01"]:
        (tmp_path / "t.json").write_text(text)
        with pytest.raises(ValueError):
            read_transforms(tmp_path / "t.json")


def test_corrupted_images(tmp_path, views):
    rng = np.random.default_rng(5)
    big = torch.nn.functional.interpolate(views.images[:1], size=(48, 64), mode="bilinear")[0]
    for ext in ("png", "jpg"):
        save_image(tmp_path / f"g.{ext}", big)
        good = (tmp_path / f"g.{ext}").read_bytes()
        outcomes = []
        for case in range(N_CASES):
            data = bytearray(good)
            if case % 2 == 0:
                data = data[: int(rng.integers(0, len(data)))]
            else:
                for _ in range(int(rng.integers(1, 10))):
                    data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
            p = tmp_path / f"c{case}.{ext}"
            p.write_bytes(bytes(data))

            def run(p=p):
                img = load_image(p)
                assert img.shape[0] == 3 and torch.isfinite(img).all()
                assert float(img.min()) >= 0 and float(img.max()) <= 1

            outcomes.append(_only_value_error(run))
        assert "error" in outcomes


def test_malformed_dataset_files(tmp_path, views):
    # ARKitScenes: bad .traj / .pincam
    write_arkitscenes_copy(views, tmp_path / "ark", "1")
    fd = tmp_path / "ark" / "Training" / "1" / "1_frames"
    traj = (fd / "lowres_wide.traj").read_text()
    for bad in ["1 2 3\n", "a b c d e f g\n", "nan 0 0 0 0 0 0\n", ""]:
        (fd / "lowres_wide.traj").write_text(bad)
        with pytest.raises(ValueError, match="traj"):
            ARKitScenes(tmp_path / "ark").load("Training/1")
    (fd / "lowres_wide.traj").write_text(traj)
    pin = next((fd / "lowres_wide_intrinsics").glob("*.pincam"))
    pin.write_text("256 192 -1 1 1 1")
    with pytest.raises(ValueError, match="pincam"):
        ARKitScenes(tmp_path / "ark").load("Training/1")
    # Replica: bad traj rows / cam_params
    write_replica_copy(views, tmp_path / "rep", "room0")
    (tmp_path / "rep" / "room0" / "traj.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="16 numbers"):
        Replica(tmp_path / "rep").load("room0")
    (tmp_path / "rep" / "cam_params.json").write_text('{"camera": {"fx": "big"}}')
    with pytest.raises(ValueError, match="positive number"):
        Replica(tmp_path / "rep")
    # Infinigen: camview without T, garbage npy
    write_infinigen_copy(views, tmp_path / "inf", "s")
    cv = next((tmp_path / "inf" / "s" / "frames" / "camview" / "camera_0").glob("*.npz"))
    np.savez(cv, K=np.eye(3))
    with pytest.raises(ValueError, match="camview"):
        Infinigen(tmp_path / "inf").load("s")
    # DTU: singular projection, garbage npz
    write_dtu_copy(views, tmp_path / "dtu", 1)
    np.savez(
        tmp_path / "dtu" / "dtu_scan1" / "cameras.npz", world_mat_0=np.zeros((4, 4)), world_mat_1=np.eye(4)
    )
    with pytest.raises(ValueError, match="singular"):
        DTU(tmp_path / "dtu").load("dtu_scan1")
    (tmp_path / "dtu" / "dtu_scan1" / "cameras.npz").write_bytes(b"PK\x03\x04junk")
    with pytest.raises(ValueError, match="cameras"):
        DTU(tmp_path / "dtu").load("dtu_scan1")
