"""No data loss, all-or-nothing outputs, no traceback for a user's mistake.

Every case of the issue through the real CLI (``voxeltto.cli.main.main``, in process), each checking
the exit code, the message's key words, the output folder and the hashes of every input file. The
model is the real ``tiny`` preset with ``--weights random`` (a tenth of a second); only the
renderer is replaced by a stand-in (the renders are not what is tested here, and the CPU renderer
costs seconds per process). The kill tests run the CLI in subprocesses and SIGKILL them in each
phase of a reconstruct into a folder holding a previous output.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import voxeltto.pipeline as pipeline
from voxeltto.cli.main import is_user_error, main
from voxeltto.io.outdir import MANIFEST, check_output_dir

H, W = 56, 84


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------
def fake_render_views(gaussians, cameras, mode="V", *, progress=False, median_bisect=0):
    n, h, w = len(cameras), cameras.height, cameras.width
    return torch.full((n, 3, h, w), 0.5), torch.ones(n, h, w), torch.ones(n, h, w)


@pytest.fixture(autouse=True)
def _fast_render(monkeypatch):
    monkeypatch.setattr("voxeltto.pipeline.run.render_views", fake_render_views)


def hashes(*paths) -> dict[str, str]:
    """sha256 of every file under the given files/folders (missing paths hash as 'missing')."""
    out = {}
    for p in map(Path, paths):
        if not p.exists():
            out[str(p)] = "missing"
        elif p.is_file():
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            for f in sorted(p.rglob("*")):
                if f.is_file() or f.is_symlink():
                    out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest() if f.is_file() else "link"
                else:
                    out[str(f)] = "dir"
    return out


def cli(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def user_error(argv, capsys, *words, watch=()):
    """Run argv; expect exit 2, a one-line message holding ``words``, no traceback, and every
    path in ``watch`` byte-identical before and after."""
    before = hashes(*watch)
    rc, _, err = cli(argv, capsys)
    line = one_line_user_error(rc, err, words)
    assert hashes(*watch) == before
    return line


def one_line_user_error(rc: int, err: str, words) -> str:
    """Exit 2, no traceback, one message line (warnings aside) holding every word; returns it."""
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("warning:", "note:"))]
    assert rc == 2, err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    for w in words:
        assert w.lower() in lines[0].lower(), f"{w!r} not in {lines[0]!r}"
    return lines[0]


def save_images(folder: Path, images: torch.Tensor, names=None) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    names = names or [f"f{i}.png" for i in range(len(images))]
    for im, n in zip(images, names):
        arr = (im.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        Image.fromarray(arr).save(folder / n)
    return names


@pytest.fixture(scope="module")
def views():
    from voxeltto.data import procedural_views

    return procedural_views(5, n_views=3, height=H, width=W, kind="room")


@pytest.fixture
def data(tmp_path, views):
    """D/images (3 PNGs) and D/cameras.json."""
    from voxeltto.io.cameras_json import write_cameras_json

    d = tmp_path / "D"
    names = save_images(d / "images", views.images)
    write_cameras_json(d / "cameras.json", views.cameras, names)
    return d


RECON = ["reconstruct", "--weights", "random", "--preset", "tiny", "--quiet", "--no-report"]


def recon(d: Path, out: Path, *extra):
    return [*RECON, "--images", d / "images", *extra, "--out", out]


@pytest.fixture
def good_output(data, tmp_path, capsys):
    out = tmp_path / "out"
    rc, _, err = cli(recon(data, out), capsys)
    assert rc == 0, err
    return out


def is_complete_output(out: Path) -> bool:
    """The folder holds exactly the files its manifest lists (and the manifest), all readable."""
    man = json.loads((out / MANIFEST).read_text())
    listed = set(man["files"])
    present = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} - {MANIFEST}
    if present != listed or "scene.ply" not in listed:
        return False
    json.loads((out / "summary.json").read_text())
    from voxeltto.io.ply import read_ply

    read_ply(out / "scene.ply")
    return True


# ------------------------------------------------------------------------------------------------
# 1. data loss
# ------------------------------------------------------------------------------------------------
def test_out_holding_the_cameras_input_is_refused_and_untouched(data, views, capsys):
    from voxeltto.io import colmap as colmap_io

    names = sorted(p.name for p in (data / "images").iterdir())
    model = colmap_io.cameras_to_model(views.cameras.to(dtype=torch.float64), names)
    colmap_io.write_model(model, data / "colmap" / "sparse" / "0", binary=False)
    (data / "depth").mkdir()
    np.save(data / "depth" / "mine.npy", np.arange(5.0))
    user_error(recon(data, data, "--cameras", data / "colmap" / "sparse" / "0"), capsys,
               "--out", "input", "never", watch=[data])
    assert (data / "colmap" / "sparse" / "0" / "cameras.txt").is_file()


def test_out_with_foreign_files_is_refused_before_any_work(data, tmp_path, capsys, monkeypatch):
    out = tmp_path / "mine"
    (out / "depth").mkdir(parents=True)
    (out / "depth" / "notes.txt").write_text("my notes")
    (out / "renders").mkdir()
    (out / "renders" / "a.png").write_bytes(b"png")
    monkeypatch.setattr("voxeltto.pipeline.run.load_backend", lambda *a, **k: pytest.fail("model loaded"))
    user_error(recon(data, out), capsys, "did not write", "depth/notes.txt", "untouched",
               watch=[data, out])


def test_earlier_output_is_replaced_and_user_file_added_to_it_protects_it(good_output, data, capsys):
    rc, _, err = cli(recon(data, good_output), capsys)  # ours: replaced
    assert rc == 0, err and is_complete_output(good_output)
    (good_output / "depth" / "my_edit.txt").write_text("keep me")
    user_error(recon(data, good_output), capsys, "did not write", "depth/my_edit.txt",
               watch=[data, good_output])


# ------------------------------------------------------------------------------------------------
# 2. all-or-nothing, stale staging folders
# ------------------------------------------------------------------------------------------------
def test_failure_while_writing_keeps_the_old_output_and_leaves_nothing(good_output, data, capsys,
                                                                       monkeypatch):
    def boom(*a, **k):
        raise OSError(28, "disk full (simulated)")

    monkeypatch.setattr("voxeltto.pipeline.outputs.save_png", boom)
    user_error(recon(data, good_output), capsys, "disk full", watch=[data, good_output])
    assert sorted(p.name for p in good_output.parent.iterdir()) == ["D", "out"]


def test_failure_at_the_swap_keeps_the_old_output(good_output, data, capsys, monkeypatch):
    import voxeltto.io.outdir as outdir

    def broken(stage, target):
        raise OSError(5, "rename failed (simulated)")

    monkeypatch.setattr(outdir, "_swap_in", broken)
    user_error(recon(data, good_output), capsys, "rename failed", watch=[data, good_output])
    assert sorted(p.name for p in good_output.parent.iterdir()) == ["D", "out"]


def user_error_without_dac_override(argv, capsys, *words, watch=()):
    """``user_error`` where permission bits bind: in-process for a normal user; as root (CI), the CLI
    runs in a subprocess without CAP_DAC_OVERRIDE / CAP_DAC_READ_SEARCH (``setpriv``), so the
    folders' modes apply to it as to anyone, and it must not have started any work (no
    "loading model" line: progress is on)."""
    if os.geteuid() != 0:
        return user_error(argv, capsys, *words, watch=watch)
    import shutil
    import subprocess
    import sys

    if shutil.which("setpriv") is None:
        pytest.fail("running as root needs util-linux's setpriv to drop CAP_DAC_OVERRIDE for this test")
    before = hashes(*watch)
    cmd = ["setpriv", "--bounding-set", "-dac_override,-dac_read_search", "--", sys.executable, "-m",
           "voxeltto.cli.main", *[str(a) for a in argv if a != "--quiet"]]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert "loading model" not in p.stderr + p.stdout, p.stderr
    line = one_line_user_error(p.returncode, p.stderr, words)
    assert hashes(*watch) == before
    return line


def test_read_only_subfolder_of_the_old_output_is_found_before_any_work(good_output, data, capsys):
    (good_output / "depth").chmod(0o555)
    try:
        user_error_without_dac_override(recon(data, good_output), capsys, "read-only", "depth",
                                        watch=[data, good_output])
    finally:
        (good_output / "depth").chmod(0o755)


def test_stale_partial_folders_of_dead_runs_are_removed(good_output, data, capsys):
    from voxeltto.io.atomic import owned_name

    dead = 2 ** 22 + 12345  # above the default pid_max: no such process
    stale = [good_output.parent / owned_name("out", "partial", dead),
             good_output.parent / owned_name("out", "old", dead)]
    for s in stale:
        (s / "depth").mkdir(parents=True)
        (s / "depth" / "x.npy").write_bytes(b"x")
    (good_output / (owned_name("scene.ply", "tmp", dead) + ".tmp")).write_bytes(b"half")
    rc, _, err = cli(recon(data, good_output), capsys)
    assert rc == 0, err
    assert not any(s.exists() for s in stale)
    assert sorted(p.name for p in good_output.parent.iterdir()) == ["D", "out"]
    assert is_complete_output(good_output)


def test_old_output_put_back_when_the_two_rename_fallback_died_between_renames(good_output, data, capsys):
    from voxeltto.io.atomic import owned_name

    dead = 2 ** 22 + 12346
    before = {Path(f).relative_to(good_output): h for f, h in hashes(good_output).items()}
    old = good_output.parent / owned_name("out", "old", dead)
    good_output.rename(old)
    (good_output.parent / owned_name("out", "partial", dead)).mkdir()
    check_output_dir(good_output)  # what the next run does first
    assert {Path(f).relative_to(good_output): h for f, h in hashes(good_output).items()} == before
    assert sorted(p.name for p in good_output.parent.iterdir()) == ["D", "out"]


# ------------------------------------------------------------------------------------------------
# 3. checked before the computation
# ------------------------------------------------------------------------------------------------
def test_out_is_a_file_found_before_any_work(data, tmp_path, capsys, monkeypatch):
    f = tmp_path / "afile"
    f.write_text("mine")
    monkeypatch.setattr("voxeltto.pipeline.run.load_backend", lambda *a, **k: pytest.fail("model loaded"))
    user_error(recon(data, f), capsys, "is a file", "folder", watch=[data, f])


def test_out_under_a_file_found_before_any_work(data, tmp_path, capsys, monkeypatch):
    f = tmp_path / "afile"
    f.write_text("mine")
    monkeypatch.setattr("voxeltto.pipeline.run.load_backend", lambda *a, **k: pytest.fail("model loaded"))
    user_error(recon(data, f / "sub"), capsys, "is a file", watch=[data, f])


def test_out_in_a_read_only_folder_found_before_any_work(data, tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    monkeypatch.setattr("voxeltto.pipeline.run.load_backend", lambda *a, **k: pytest.fail("model loaded"))
    try:
        user_error_without_dac_override(recon(data, ro / "out"), capsys, "not writable", watch=[data, ro])
    finally:
        ro.chmod(0o755)


# ------------------------------------------------------------------------------------------------
# 4. tracebacks for a user's mistake or an interrupt
# ------------------------------------------------------------------------------------------------
@pytest.fixture
def empty_scene(good_output):
    from voxeltto.core import Gaussians
    from voxeltto.io.ply import write_ply

    write_ply(good_output / "scene.ply", Gaussians(torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3),
                                                   torch.zeros(0), torch.zeros(0, 1, 3)))
    return good_output


def test_render_of_an_empty_scene(empty_scene, tmp_path, capsys):
    user_error(["render", "--scene", empty_scene, "--out", tmp_path / "r"], capsys, "no Gaussians",
               "0 vertices",
               watch=[empty_scene])
    assert not (tmp_path / "r").exists()


def test_export_of_an_empty_scene_writes_nothing(empty_scene, tmp_path, capsys):
    user_error(["export", "--scene", empty_scene, "--format", "splat", "--out", tmp_path / "e.splat"], capsys,
               "no Gaussians", watch=[empty_scene])
    assert not (tmp_path / "e.splat").exists()


def test_export_ply_into_an_existing_folder(good_output, tmp_path, capsys):
    d = tmp_path / "somewhere"
    d.mkdir()
    user_error(["export", "--scene", good_output, "--format", "ply", "--out", d], capsys, "is a folder",
               "file path", watch=[good_output, d])


def test_export_colmap_and_render_onto_a_file(good_output, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("mine")
    user_error(["export", "--scene", good_output, "--format", "colmap", "--out", f], capsys, "is a file",
               watch=[good_output, f])
    user_error(["render", "--scene", good_output, "--out", f], capsys, "is a file", watch=[good_output, f])


def test_export_never_overwrites_a_file_it_did_not_write_nor_its_input(good_output, tmp_path, capsys):
    f = tmp_path / "copy.ply"
    f.write_text("mine")
    user_error(["export", "--scene", good_output, "--format", "ply", "--out", f], capsys, "exists",
               "did not write", watch=[good_output, f])
    user_error(["export", "--scene", good_output, "--format", "ply", "--out", good_output / "scene.ply"],
               capsys, "input", watch=[good_output])


def test_export_defaults_inside_the_scene_can_be_repeated_and_stay_ours(good_output, data, capsys):
    for _ in range(2):
        for fmt in ("splat", "colmap"):
            rc, _, err = cli(["export", "--scene", good_output, "--format", fmt], capsys)
            assert rc == 0, err
    assert (good_output / "scene.splat").is_file()
    assert (good_output / "colmap_export" / "cameras.txt").is_file()
    rc, _, err = cli(recon(data, good_output), capsys)  # the folder with its exports is still ours
    assert rc == 0, err and is_complete_output(good_output)


def test_view_port_out_of_range(good_output, capsys):
    user_error(["view", "--scene", good_output, "--port", "99999", "--no-browser"], capsys, "--port", "65535",
               watch=[good_output])


def test_train_with_an_infinite_learning_rate(tmp_path, capsys):
    out = tmp_path / "run"
    user_error(["train", "toy", "optim.lr=inf", f"run.out_dir={out}"], capsys, "optim.lr", "finite")
    assert not out.exists()


def test_ctrl_c_is_one_line_exit_130_and_nothing_written(data, good_output, tmp_path, capsys, monkeypatch):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    for where in ("voxeltto.pipeline.reconstruct", "voxeltto.pipeline.outputs.write_outputs"):
        with monkeypatch.context() as m:
            m.setattr(where, interrupted)
            for out in (tmp_path / "new", good_output):
                before = hashes(data, out)
                rc, _, err = cli(recon(data, out), capsys)
                assert rc == 130, err
                assert "Traceback" not in err and "interrupted, nothing written" in err
                lines = [ln for ln in err.splitlines()
                         if ln.strip() and not ln.startswith(("warning:", "note:"))]
                assert len(lines) == 1, err
                assert hashes(data, out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D", "out"]


def test_internal_error_shows_the_traceback_and_asks_to_report(data, tmp_path, capsys, monkeypatch):
    def bug(*a, **k):
        raise RuntimeError("an internal bug")

    monkeypatch.setattr(pipeline, "reconstruct", bug)
    rc, _, err = cli(recon(data, tmp_path / "o"), capsys)
    assert rc == 1
    assert "Traceback" in err and "an internal bug" in err and "report" in err and "bug in voxeltto" in err
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------------
# 5. sizes
# ------------------------------------------------------------------------------------------------
def test_tiny_preset_scales_168x224_to_its_84x112_and_says_so(tmp_path, capsys):
    from voxeltto.data import procedural_views

    v = procedural_views(6, n_views=2, height=168, width=224, kind="room")
    save_images(tmp_path / "D" / "images", v.images)
    out = tmp_path / "out"
    rc, _, err = cli([*RECON[:-2], "--images", tmp_path / "D" / "images", "--out", out], capsys)
    assert rc == 0, err
    assert "168x224 -> 84x112" in err and "aspect kept" in err  # x0.5: 112 px, the preset's longest side
    s = json.loads((out / "summary.json").read_text())
    assert s["size"] == [84, 112] and s["sizing"]["input"] == [168, 224] and s["sizing"]["resized"]
    assert np.load(out / "depth" / "f0.npy").shape == (84, 112)


@pytest.mark.parametrize("hw", [(1, 1), (2, 96), (20, 84)])
def test_tiny_images_are_refused(tmp_path, capsys, hw):
    d = tmp_path / "D" / "images"
    save_images(d, torch.rand(2, 3, *hw))
    user_error([*RECON, "--images", d, "--out", tmp_path / "o"], capsys, "too small" if min(hw) < 28 else "",
               f"{hw[0]}x{hw[1]}", watch=[d])
    assert not (tmp_path / "o").exists()


def test_extreme_aspect_is_refused_not_stretched(tmp_path, capsys):
    d = tmp_path / "D" / "images"
    save_images(d, torch.rand(2, 3, 30, 600))
    user_error([*RECON, "--images", d, "--out", tmp_path / "o"], capsys, "30x600", "aspect", watch=[d])


def test_not_multiple_of_14_is_centre_cropped_and_recorded(tmp_path, capsys):
    d = tmp_path / "D" / "images"
    save_images(d, torch.rand(2, 3, 60, 80))
    rc, _, err = cli([*RECON[:-2], "--images", d, "--out", tmp_path / "o"], capsys)
    assert rc == 0, err and "centre-cropped 60x80 -> 56x70" in err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["size"] == [56, 70] and s["sizing"]["cropped"] and not s["sizing"]["resized"]


def test_presets_state_their_size():
    from voxeltto.model import VoxelTTOConfig

    assert VoxelTTOConfig.preset("tiny").process_res == 112
    assert VoxelTTOConfig.preset("da3-base").process_res == 504


# ------------------------------------------------------------------------------------------------
# 6. misleading messages, camera plausibility
# ------------------------------------------------------------------------------------------------
def _cameras_json(data, **change):
    doc = json.loads((data / "cameras.json").read_text())
    frames_change = change.pop("frames", None)
    doc.update(change)
    if frames_change:
        for fr in doc["frames"]:
            frames_change(fr)
    p = data / "cams2.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("version", ["1", 1.0, 0, -5])
def test_cameras_json_bad_version(data, tmp_path, capsys, version):
    p = _cameras_json(data, version=version)
    err = user_error(recon(data, tmp_path / "o", "--cameras", p), capsys, "version", "whole number",
                     watch=[data])
    assert "newer" not in err


def test_cameras_json_wrong_format_is_named(data, tmp_path, capsys):
    p = _cameras_json(data, format="someone-else")
    err = user_error(recon(data, tmp_path / "o", "--cameras", p), capsys, "'format'", "someone-else",
                     watch=[data])
    assert "transform_matrix" not in err


def _set_K(fx=None, cx=None):
    def f(fr):
        if fx is not None:
            fr["K"][0][0] = fx
        if cx is not None:
            fr["K"][0][2] = cx
    return f


@pytest.mark.parametrize("change, words", [(_set_K(fx=1e-9), ("focal", "implausible", "pixels")),
                                           (_set_K(cx=-1e6), ("principal point", "outside"))])
def test_absurd_intrinsics_refused_before_work(data, tmp_path, capsys, monkeypatch, change, words):
    p = _cameras_json(data, frames=change)
    monkeypatch.setattr("voxeltto.pipeline.run.load_backend", lambda *a, **k: pytest.fail("model loaded"))
    err = user_error(recon(data, tmp_path / "o", "--cameras", p), capsys, *words, watch=[data])
    assert "voxel size" not in err and "voxel grid" not in err


def test_mixed_aspect_message_speaks_cli(data, tmp_path, capsys):
    Image.new("RGB", (60, 60)).save(data / "images" / "square.png")
    err = user_error(recon(data, tmp_path / "o"), capsys, "aspect", "crop", watch=[data])
    assert "size_policy" not in err


def test_folder_among_image_files(data, tmp_path, capsys):
    err = user_error([*RECON, "--images", data / "images" / "f0.png", data / "images",
                      "--out", tmp_path / "o"],
                     capsys, "is a folder", "not both", watch=[data])
    assert "does not exist" not in err


def test_scene_given_as_the_ply_file(good_output, tmp_path, capsys):
    err = user_error(["render", "--scene", good_output / "scene.ply", "--out", tmp_path / "r"], capsys,
                     "is a file", f"pass {good_output}", watch=[good_output])
    assert "no such scene folder" not in err


def test_torch_pickle_as_weights(data, tmp_path, capsys):
    w = tmp_path / "w.safetensors"
    torch.save({"a": torch.zeros(2)}, w)
    err = user_error(["reconstruct", "--images", data / "images", "--weights", w, "--quiet", "--out",
                      tmp_path / "o"], capsys, "pickle", "safetensors", "convert", watch=[data, w])
    assert "header too large" not in err.lower()


def test_ply_with_flipped_header_bytes(good_output, tmp_path, capsys):
    p = good_output / "scene.ply"
    b = bytearray(p.read_bytes())
    b[:3] = bytes(x ^ 0xFF for x in b[:3])
    p.write_bytes(bytes(b))
    err = user_error(["render", "--scene", good_output, "--out", tmp_path / "r"], capsys,
                     "not a readable PLY",
                     watch=[good_output])
    assert "codec" not in err


# ------------------------------------------------------------------------------------------------
# 7. smaller
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flag", [["--frames", "-4"], ["--fps", "0"]])
def test_render_bad_video_values_create_nothing(good_output, tmp_path, capsys, flag):
    user_error(["render", "--scene", good_output, "--trajectory", "orbit", *flag, "--out", tmp_path / "v"],
               capsys, flag[0], watch=[good_output])
    assert not (tmp_path / "v").exists()


def test_one_view_with_a_camera_is_refused(data, tmp_path, capsys):
    err = user_error(recon(data, tmp_path / "o", "--cameras", data / "cameras.json", "--max-views", "1"),
                     capsys, "at least 2", "--cameras", watch=[data])
    assert "model's frame" in err


@pytest.mark.parametrize("umask, fmode, dmode", [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700)])
def test_permissions_follow_the_umask(data, tmp_path, capsys, umask, fmode, dmode):
    old = os.umask(umask)
    try:
        out = tmp_path / "o"
        rc, _, err = cli([*RECON[:-1], "--images", data / "images", "--out", out], capsys)  # with report
        assert rc == 0, err
        rc, _, err = cli(["export", "--scene", out, "--format", "splat"], capsys)
        assert rc == 0, err
    finally:
        os.umask(old)
    modes = {p.relative_to(out).as_posix(): stat.S_IMODE(p.stat().st_mode) for p in [out, *out.rglob("*")]}
    for name in ("scene.ply", "cameras.json", "report.html", "summary.json", "scene.splat", "depth/f0.npy"):
        assert modes[name] == fmode, (name, oct(modes[name]))
    for name in (".", "depth", "colmap"):
        assert modes[name] == dmode, (name, oct(modes[name]))


# ------------------------------------------------------------------------------------------------
# fuzz: camera files and PLY headers never give a traceback
# ------------------------------------------------------------------------------------------------
hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies

_json_scalar = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                         st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
_json = st.recursive(_json_scalar, lambda c: st.one_of(st.lists(c, max_size=5),
                                                      st.dictionaries(st.text(max_size=8), c, max_size=5)),
                     max_leaves=25)


def _mutated_doc(base: dict):
    keys = list(base) + ["frames"]
    return st.builds(lambda k, v, drop: {**{kk: vv for kk, vv in base.items() if kk != drop}, k: v},
                     st.sampled_from(keys), _json, st.sampled_from([None, *keys]))


def _frame_mutation():
    keys = ["file_path", "transform_matrix", "w2c", "K", "w", "h", "fl_x", "cx"]
    return st.tuples(st.sampled_from(keys), _json)


def _no_traceback(fn, path):
    try:
        fn(path)
    except Exception as e:  # what the CLI would do with it
        assert is_user_error(e), f"{type(e).__name__}: {e}"


@hypothesis.settings(max_examples=150, deadline=None, derandomize=True)
@hypothesis.given(data=st.data())
def test_fuzz_camera_files(tmp_path_factory, data):
    from voxeltto.data.inputs import load_cameras_file

    d = tmp_path_factory.mktemp("fuzz", numbered=True)
    c2w = np.eye(4).tolist()
    bases = {
        "transforms.json": {"camera_model": "OPENCV", "fl_x": 50.0, "fl_y": 50.0, "cx": 42.0, "cy": 28.0,
                            "w": 84, "h": 56,
                            "frames": [{"file_path": "images/f0.png", "transform_matrix": c2w}]},
        "cameras.json": {"format": "voxeltto-cameras", "version": 1, "convention": "opencv-w2c",
                         "frames": [{"file_path": "f0.png", "w2c": c2w, "width": 84, "height": 56,
                                     "K": [[50.0, 0.0, 42.0], [0.0, 50.0, 28.0], [0.0, 0.0, 1.0]]}]},
    }
    name = data.draw(st.sampled_from(sorted(bases)))
    doc = data.draw(_mutated_doc(bases[name]))
    if data.draw(st.booleans()) and isinstance(doc.get("frames"), list) and doc["frames"] and \
            isinstance(doc["frames"][0], dict):
        k, v = data.draw(_frame_mutation())
        doc["frames"] = [{**doc["frames"][0], k: v}]
    p = d / name
    p.write_text(json.dumps(doc, allow_nan=True))
    _no_traceback(load_cameras_file, p)
    raw = data.draw(st.binary(max_size=64))
    p.write_bytes(raw)  # not JSON at all
    _no_traceback(load_cameras_file, p)


@hypothesis.settings(max_examples=150, deadline=None, derandomize=True)
@hypothesis.given(data=st.data())
def test_fuzz_ply_headers(tmp_path_factory, data):
    from voxeltto.io.ply import ply_property_names, read_ply

    d = tmp_path_factory.mktemp("ply", numbered=True)
    names = ply_property_names(0)
    n = data.draw(st.integers(-2, 3))
    lines = ["ply", data.draw(st.sampled_from(["format binary_little_endian 1.0", "format ascii 1.0",
                                                "format binary_big_endian 1.0", "format nonsense 9"])),
             f"element vertex {n}"]
    lines += [f"property {data.draw(st.sampled_from(['float', 'double', 'uchar', 'int', 'blob']))} {nm}"
              for nm in names if data.draw(st.integers(0, 20)) > 0]
    if data.draw(st.booleans()):
        lines.insert(data.draw(st.integers(0, len(lines))), data.draw(st.text(max_size=20)))
    lines.append("end_header")
    head = "\n".join(lines).encode("utf-8", "surrogatepass") + b"\n"
    if data.draw(st.booleans()):
        i = data.draw(st.integers(0, len(head) - 1))
        head = head[:i] + bytes([data.draw(st.integers(0, 255))]) + head[i + 1:]
    body = data.draw(st.binary(max_size=400))
    p = d / "scene.ply"
    p.write_bytes(head + body)
    _no_traceback(read_ply, p)


# ------------------------------------------------------------------------------------------------
# kill tests: SIGKILL in every phase of a reconstruct into a folder holding a previous output
# ------------------------------------------------------------------------------------------------
# The child runs the real CLI with the renderer stubbed (as above) and prints a marker when it
# enters each phase, holding it open 0.15 s (the phase it is to be killed in: until the kill
# arrives) so that a kill at a random moment after the marker lands inside it; the swap
# windows (between the exchange and the removal of the old output) are
# hit the same way.
CHILD = r"""
import os, sys, time, torch
import voxeltto.pipeline.outputs as PO
import voxeltto.pipeline.run as P
import voxeltto.io.outdir as O

HOLD = 0.15
KILL_PHASE = os.environ.get("KILL_PHASE")
def mark(name):
    print("PHASE " + name, file=sys.stderr, flush=True)
    # the phase to be killed in is held until the kill arrives, however late the parent reads the
    # marker (two children run at once: one may be read only after the other was killed)
    time.sleep(60 if name == KILL_PHASE else HOLD)

def render(g, cams, mode="V", *, progress=False, median_bisect=0):
    mark("render")
    n, h, w = len(cams), cams.height, cams.width
    return torch.full((n, 3, h, w), 0.5), torch.ones(n, h, w), torch.ones(n, h, w)

def wrap(mod, name, phase):
    f = getattr(mod, name)
    def g(*a, **k):
        mark(phase)
        return f(*a, **k)
    setattr(mod, name, g)

P.render_views = render
wrap(P, "load_backend", "model")
wrap(PO, "write_outputs", "write")
wrap(O, "_write_manifest", "manifest")
swap = O._swap_in
def swap_in(stage, target):
    mark("swap")
    rm = O._make_removable
    O._make_removable = lambda p: (mark("remove_old"), rm(p))
    try:
        swap(stage, target)
    finally:
        O._make_removable = rm
    mark("swapped")
O._swap_in = swap_in
from voxeltto.cli.main import main
mark("start")
sys.exit(main(sys.argv[1:]))
"""

PHASES = ["start", "model", "render", "write", "manifest", "swap", "remove_old", "swapped"]


def _spawn(args, env):
    return subprocess.Popen([sys.executable, "-c", CHILD, *map(str, args)], stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, env=env, text=True)


def _kill_at(proc, phase, delay):
    """SIGKILL ``proc`` ``delay`` s after it printed the phase marker (or when it ends)."""
    for line in proc.stderr:
        if line.strip() == f"PHASE {phase}":
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=60)
    return proc.returncode


def test_sigkill_in_every_phase_leaves_the_old_or_the_new_output(data, good_output, tmp_path):
    import shutil

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    old = hashes(good_output)
    rng = random.Random(21)
    plan = [(ph, rng.uniform(0.0, 0.14)) for ph in PHASES for _ in range(3)]  # 24 kills
    results = {"old": 0, "new": 0}
    for k in range(0, len(plan), 2):  # two at a time (2 cores)
        jobs = []
        for j, (phase, delay) in enumerate(plan[k:k + 2]):
            base = tmp_path / f"k{k + j}"
            base.mkdir()
            out = base / "out"
            shutil.copytree(good_output, out)
            p = _spawn(recon(data, out), {**env, "KILL_PHASE": phase})
            jobs.append((p, phase, delay, out))
        for p, phase, delay, out in jobs:
            rc = _kill_at(p, phase, delay)
            assert rc == -signal.SIGKILL, (phase, rc)  # every phase is reached before the end
            assert out.is_dir(), phase
            now = hashes(out)
            same = {Path(f).relative_to(out): h for f, h in now.items()} == \
                {Path(f).relative_to(good_output): h for f, h in old.items()}
            assert same or is_complete_output(out), phase
            results["old" if same else "new"] += 1
            extra = sorted(x.name for x in out.parent.iterdir() if x.name != "out")
            assert all(x.startswith((".out.partial-", ".out.old-")) for x in extra), extra
            check_output_dir(out)  # the next run's clean-up: nothing else is left
            assert sorted(x.name for x in out.parent.iterdir()) == ["out"]
    assert results["old"] > 0 and results["new"] > 0, results
    # and an uninterrupted child finishes with a complete new output
    p = _spawn(recon(data, good_output), env)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert is_complete_output(good_output)
