"""Issue 20: a user's mistake raises the specific ``UserError`` subclass (the CLI prints it as one
line, exit 2); an internal invariant stays a plain builtin (a bug: traceback). Small files in tmp_path."""

from __future__ import annotations

import ast
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from voxeltto.core.errors import (
    CheckpointError,
    ConfigError,
    InputError,
    InputNotFoundError,
    UserError,
    VoxelTTOWarning,
    WeightsError,
)

torch.set_num_threads(1)
SRC = Path(__file__).resolve().parents[1] / "src" / "voxeltto"


def _raises(cls, fn, *args, match=None, **kw):
    """``fn`` raises exactly-this-branch ``cls`` (a UserError), not merely a ValueError."""
    with pytest.raises(cls, match=match) as e:
        fn(*args, **kw)
    assert isinstance(e.value, UserError), type(e.value)
    return e.value


# -- images ------------------------------------------------------------------------------------
def test_images(tmp_path):
    from voxeltto.io.images import list_images, load_depth_png, load_image, load_images

    bad = tmp_path / "a.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    _raises(InputError, load_image, bad, match="a.png")
    e = _raises(InputNotFoundError, load_image, tmp_path / "missing.png")
    assert isinstance(e, FileNotFoundError) and isinstance(e, ValueError)
    _raises(InputError, list_images, tmp_path / "nope")
    _raises(InputError, load_images, [bad])
    from PIL import Image

    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "rgb.png")
    _raises(InputError, load_depth_png, tmp_path / "rgb.png", 1000.0, match="single-channel")


# -- camera files --------------------------------------------------------------------------------
def test_transforms_json_missing_key(tmp_path):
    from voxeltto.io.nerfstudio import read_transforms

    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 10, "frames": [{"file_path": "a.png"}]}))
    _raises(InputError, read_transforms, tmp_path, match="transform_matrix")
    _raises(InputNotFoundError, read_transforms, tmp_path / "empty")
    (tmp_path / "transforms.json").write_text("{not json")
    _raises(InputError, read_transforms, tmp_path / "transforms.json", match="not valid JSON")


def _colmap(d: Path, model: str, params: str) -> Path:
    d.mkdir()
    (d / "cameras.txt").write_text(f"1 {model} 64 48 {params}\n")
    (d / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (d / "points3D.txt").write_text("")
    return d


def test_colmap_unsupported_and_unknown_camera_model(tmp_path):
    from voxeltto.io.colmap import model_to_cameras, read_model

    model = read_model(_colmap(tmp_path / "fish", "OPENCV_FISHEYE", "50 50 32 24 0 0 0 0"))
    _raises(InputError, model_to_cameras, model, match="not supported")
    foo = _colmap(tmp_path / "foo", "FOO", "50 32 24")
    _raises(InputError, read_model, foo, match="unknown camera model")
    _raises(InputError, read_model, tmp_path / "no_model", match="no COLMAP model")


def test_cameras_json(tmp_path):
    from voxeltto.io.cameras_json import read_cameras_json

    p = tmp_path / "cameras.json"
    p.write_text(json.dumps({"format": "voxeltto-cameras", "version": 1,
                             "frames": [{"file_path": "a.png", "width": 8, "height": 8}]}))
    _raises(InputError, read_cameras_json, p, match="missing")
    e = _raises(InputNotFoundError, read_cameras_json, tmp_path / "nope.json")
    assert isinstance(e, FileNotFoundError)


# -- scenes ------------------------------------------------------------------------------------
def test_ply_without_gaussian_properties(tmp_path):
    from plyfile import PlyData, PlyElement

    from voxeltto.io.ply import read_ply
    from voxeltto.io.splat import read_splat

    v = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "points.ply"))
    _raises(InputError, read_ply, tmp_path / "points.ply", match="missing properties")
    (tmp_path / "junk.ply").write_bytes(b"not a ply")
    _raises(InputError, read_ply, tmp_path / "junk.ply")
    assert isinstance(_raises(InputNotFoundError, read_ply, tmp_path / "none.ply"), FileNotFoundError)
    (tmp_path / "x.splat").write_bytes(b"\0" * 31)
    _raises(InputError, read_splat, tmp_path / "x.splat", match="32-byte")


# -- datasets and views ------------------------------------------------------------------------
def test_dataset_layout(tmp_path):
    from voxeltto.data.datasets import get_dataset
    from voxeltto.data.views import Views

    _raises(InputNotFoundError, get_dataset, "replica", tmp_path / "no_such_root")
    _raises(InputError, get_dataset, "no-such-dataset", tmp_path)
    (tmp_path / "data").mkdir()
    ds = get_dataset("replica", tmp_path)
    _raises(InputError, ds.load, "missing-scene")
    (tmp_path / "v.safetensors").write_bytes(b"\x08\0\0\0\0\0\0\0{broken}")
    _raises(InputError, Views.load, tmp_path / "v.safetensors", match="not a valid VoxelTTO views file")


# -- configs -------------------------------------------------------------------------------------
def test_config_errors(tmp_path):
    import voxeltto.core.config as core_config
    import voxeltto.train.config as train_config
    from voxeltto.data.sampling import SamplingConfig

    assert core_config.ConfigError is ConfigError and train_config.ConfigError is ConfigError
    _raises(ConfigError, SamplingConfig.from_dict, {"min_framez": 3}, match="unknown key")
    _raises(ConfigError, SamplingConfig.preset, "no-such-preset", match="unknown SamplingConfig preset")
    _raises(ConfigError, SamplingConfig.preset("train").override, ["crop.x=1"])
    _raises(ConfigError, SamplingConfig.load, tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1, 2\n")
    _raises(ConfigError, SamplingConfig.load, tmp_path / "bad.yaml", match="not valid YAML")


def test_config_save_writes_atomically_without_io(tmp_path):
    from voxeltto.data.sampling import SamplingConfig

    cfg = SamplingConfig.preset("train")
    for name in ("deep/s.yaml", "s.json"):
        cfg.save(tmp_path / name)
        assert SamplingConfig.load(tmp_path / name) == cfg
        assert (tmp_path / name).read_text() == cfg.dumps(name)
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["s.json", "s.yaml"]


# -- weights and checkpoints ---------------------------------------------------------------------
def test_corrupt_safetensors_is_a_weights_error(tmp_path):
    from voxeltto.vfm import checkpoint as vck

    p = tmp_path / "model.safetensors"
    p.write_bytes(b"\xff" * 64)
    _raises(WeightsError, vck.read_safetensors, p, match="not a readable safetensors")
    _raises(WeightsError, vck.resolve_checkpoint, tmp_path / "nothing-here")
    (tmp_path / "config.json").write_text("{oops")
    _raises(WeightsError, vck.resolve_checkpoint, p, match="config.json")
    assert not hasattr(vck, "CheckpointError")  # DA3 weights problems are WeightsError, one class


def test_missing_or_broken_training_checkpoint(tmp_path):
    from voxeltto.train import checkpoint as ck

    assert ck.CheckpointError is CheckpointError
    _raises(CheckpointError, ck.load_checkpoint, tmp_path / "no_such_run")
    d = tmp_path / "step_1"
    d.mkdir()
    for name in (ck.WEIGHTS, ck.STATE):
        (d / name).write_bytes(b"x")
    (d / ck.META).write_text(json.dumps({"format": ck.FORMAT}))  # no "step"
    _raises(CheckpointError, ck.load_checkpoint, d, match="unreadable")


# -- internal invariants stay bugs -----------------------------------------------------------------
def test_internal_shape_mismatch_is_not_a_user_error():
    from voxeltto.core import Cameras
    from voxeltto.data.views import Views

    cams = Cameras(torch.eye(4)[None].repeat(2, 1, 1), torch.eye(3)[None].repeat(2, 1, 1), 8, 8)
    with pytest.raises(ValueError) as e:
        Views(torch.zeros(2, 3, 8, 8), cams, depths=torch.zeros(2, 4, 4))
    assert not isinstance(e.value, UserError)
    with pytest.raises(ValueError) as e:
        Cameras(torch.eye(4)[None], torch.eye(3)[None].repeat(2, 1, 1), 8, 8)
    assert not isinstance(e.value, UserError)


# -- one warnings route ----------------------------------------------------------------------------
def test_resample_warning_is_a_voxeltto_warning():
    from voxeltto.core import Cameras
    from voxeltto.data.datasets.base import SceneDataset
    from voxeltto.data.sampling import ClipSampler
    from voxeltto.data.views import Views

    class Flaky(SceneDataset):
        name = "flaky"
        frame_gap = (1, 3)

        def __init__(self) -> None:
            pass

        def scenes(self):
            return ["bad", "good"]

        def frames(self, scene):
            return ["0", "1", "2", "3"]

        def load(self, scene, indices=None, *, load_depth=True):
            if scene == "bad":
                raise InputError("bad: corrupt frame")
            n = len(self._pick(4, indices, scene))
            eye4, eye3 = torch.eye(4).repeat(n, 1, 1), torch.eye(3).repeat(n, 1, 1)
            return Views(torch.zeros(n, 3, 4, 4), Cameras(eye4, eye3, 4, 4))

    s = ClipSampler(Flaky(), min_frames=2, max_frames=2, size=None, on_error="resample")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        for i in range(10):
            s.sample(i)
    assert s.failures and w and all(issubclass(x.category, VoxelTTOWarning) for x in w)
    assert issubclass(VoxelTTOWarning, UserWarning)


# -- the layer rules this sweep fixed ---------------------------------------------------------------
def _voxeltto_imports(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the package
                pkg = ".".join(["voxeltto", *path.relative_to(SRC).parent.parts][: 1 + len(
                    path.relative_to(SRC).parent.parts) - (node.level - 1)])
                out.append(f"{pkg}.{node.module}" if node.module else pkg)
            elif node.module and node.module.split(".")[0] == "voxeltto":
                out.append(node.module)
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names if a.name.split(".")[0] == "voxeltto"]
    return out


def test_no_upward_imports_in_swept_modules():
    assert _voxeltto_imports(SRC / "io" / "atomic.py") == []
    assert not [m for m in _voxeltto_imports(SRC / "core" / "config.py") if not m.startswith("voxeltto.core")]
    assert not [m for m in _voxeltto_imports(SRC / "io" / "images.py")
                if not m.startswith(("voxeltto.core", "voxeltto.io"))]


def test_every_exception_and_warning_of_src_is_in_the_hierarchy():
    """Every exception class defined in src derives from VoxelTTOError, and every warnings.warn in
    src passes VoxelTTOWarning (the one route of user-facing warnings)."""
    import ast
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "src" / "voxeltto"
    bad = []
    for path in sorted(src.rglob("*.py")):
        if "vendor" in path.parts:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and path.name != "errors.py":
                bases = {ast.unparse(b) for b in node.bases}
                builtin = {"Exception", "ValueError", "FileNotFoundError", "ImportError", "RuntimeError",
                           "TypeError", "OSError", "UserWarning", "RuntimeWarning", "Warning"}
                if bases & builtin:
                    bad.append(f"{path.relative_to(src)}: class {node.name}({', '.join(sorted(bases))})")
            if (isinstance(node, ast.Call) and ast.unparse(node.func) == "warnings.warn"
                    and "VoxelTTOWarning" not in ast.unparse(node)):
                bad.append(f"{path.relative_to(src)}:{node.lineno}: warnings.warn without VoxelTTOWarning")
    assert not bad, "\n".join(bad)
