"""No command overwrites or deletes what it did not write; no traceback for a user's mistake.

Each case runs the real CLI in process (the tiny preset, ``--weights random``, the renderer
replaced by a stand-in as in ``test_reliability``) and checks the exit code, the one message line
and the sha256 of every pre-existing file the user owns. The Ctrl-C cases at random moments, which
need real signals and real imports, are in ``test_interrupts``.
"""

# ruff: noqa: F811 (the fixtures come from test_reliability, by name)
from __future__ import annotations

import errno
import json
import os
import urllib.error
import urllib.request

import pytest
import torch

from test_reliability import (  # noqa: F401 (fixtures)
    _fast_render,
    cli,
    data,
    good_output,
    hashes,
    is_complete_output,
    one_line_user_error,
    recon,
    save_images,
    user_error,
    views,
)
from voxeltto.io.atomic import owned_name
from voxeltto.io.outdir import MANIFEST


def _no_model(monkeypatch):
    monkeypatch.setattr("voxeltto.pipeline.run.load_backend", lambda *a, **k: pytest.fail("model loaded"))


# ------------------------------------------------------------------------------------------------
# data loss
# ------------------------------------------------------------------------------------------------
def _user_folder(root):
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.yaml").write_text("my: own config\n")
    (root / "metrics.jsonl").write_text('{"mine": 1}\n')
    (root / "notes.txt").write_text("my notes")
    return root


TOY = ["train", "toy", "optim.steps=2", "run.val_every=0", "run.progress=false", "optim.warmup_steps=1"]


def test_train_refuses_a_folder_of_the_users_and_check_says_so(tmp_path, capsys):
    mine = _user_folder(tmp_path / "mine")
    for extra in ([], ["--check"]):
        argv = [*TOY[:1], *extra, *TOY[1:], f"run.out_dir={mine}"]
        user_error(argv, capsys, "run.out_dir", "did not write", "untouched", watch=[mine])


def test_train_resumes_its_own_run_and_refuses_another_commands_output(tmp_path, good_output, capsys):
    run = tmp_path / "run"
    rc, out, err = cli([*TOY, f"run.out_dir={run}"], capsys)
    assert rc == 0, err
    rc, out, err = cli([*TOY[:1], "--check", *TOY[1:], f"run.out_dir={run}"], capsys)
    assert rc == 0 and "resumes from step 2" in out, out + err
    rc, out, err = cli([*TOY[:-3], "optim.steps=3", "run.val_every=0", "run.progress=false",
                        "optim.warmup_steps=1", f"run.out_dir={run}"], capsys)
    assert rc == 0 and "trained steps 2..3" in out, out + err
    user_error([*TOY, f"run.out_dir={good_output}"], capsys, "output of voxeltto reconstruct",
               watch=[good_output])
    # and the other way round: a train folder is not an --out of reconstruct
    user_error(recon(good_output.parent / "D", run), capsys, "working folder of voxeltto train", watch=[run])


def _aggregate(folder, method, rows=None):
    folder.mkdir(parents=True)
    rows = rows if rows is not None else [
        {"method": method, "setting": "no-tto", "protocol": "input", "scenes": 1, "views": 3, "psnr": 20.0}]
    (folder / "aggregate.json").write_text(json.dumps({"dataset": "x", "rows": rows}))
    return folder


def test_eval_combine_never_writes_over_a_users_folder(tmp_path, capsys):
    a, b = _aggregate(tmp_path / "a", "A"), _aggregate(tmp_path / "b", "B")
    mine = tmp_path / "mine"
    mine.mkdir()
    for f in ("combined.md", "combined.csv", "combined.json"):
        (mine / f).write_text("my table")
    user_error(["eval", "--combine", a, b, "--out", mine], capsys, "did not write", "untouched",
               watch=[mine, a, b])
    rc, _, err = cli(["eval", "--combine", a, b, "--out", tmp_path / "cmp"], capsys)
    assert rc == 0, err
    assert is_ours(tmp_path / "cmp", {"combined.md", "combined.csv", "combined.json"})
    rc, _, err = cli(["eval", "--combine", a, b, "--out", tmp_path / "cmp"], capsys)  # ours: replaced
    assert rc == 0, err


def is_ours(folder, names):
    man = json.loads((folder / MANIFEST).read_text())
    return set(man["files"]) == set(names) == {p.name for p in folder.iterdir()} - {MANIFEST}


def test_eval_combine_of_rows_without_their_keys_is_one_line_and_writes_nothing(tmp_path, capsys):
    a = _aggregate(tmp_path / "a", "A")
    b = _aggregate(tmp_path / "b", "B", rows=[{"method": "B", "setting": "no-tto", "protocol": "input"}])
    user_error(["eval", "--combine", a, b, "--out", tmp_path / "cmp"], capsys, "row 0", "scenes",
               watch=[a, b])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


def test_eval_refuses_a_users_folder_before_any_work(tmp_path, capsys):
    mine = _user_folder(tmp_path / "mine")
    root = tmp_path / "dataset"
    root.mkdir()
    user_error(["eval", "--dataset", "replica", "--root", root, "--weights", "random", "--out", mine], capsys,
               "did not write", watch=[mine])


def test_lookalike_names_of_the_users_are_never_removed(good_output, data, tmp_path, capsys):
    """A user's ``.draft.tmp-99999-a`` and ``.partial-mine/`` inside an output, and a sibling
    ``.out.old-99999-mybackup/`` (dead pid, no manifest): not ours, so never deleted."""
    sib = good_output.parent / ".out.old-99999-mybackup"
    (sib / "depth").mkdir(parents=True)
    (sib / "depth" / "keep.npy").write_bytes(b"mine")
    forged = good_output.parent / owned_name("out", "partial", 2 ** 22 + 5)  # our shape, a wrong check
    forged = forged.with_name(forged.name[:-1] + ("0" if forged.name[-1] != "0" else "1"))
    forged.mkdir()
    (forged / "x.txt").write_text("mine too")
    before = hashes(sib, forged)
    rc, _, err = cli(recon(data, good_output), capsys)
    assert rc == 0, err
    assert hashes(sib, forged) == before and len(before) == 3  # depth/, depth/keep.npy, x.txt
    (good_output / ".draft.tmp-99999-a").write_text("draft")
    (good_output / ".partial-mine").mkdir()
    (good_output / ".partial-mine" / "a.txt").write_text("partial")
    line = user_error(recon(data, good_output), capsys, "did not write", "untouched",
                      watch=[good_output, sib, forged])
    assert ".draft.tmp-99999-a" in line and ".partial-mine/a.txt" in line


def test_a_nested_output_of_another_command_is_refused_not_deleted(good_output, data, tmp_path, capsys):
    nested = good_output / "renders_again"
    rc, _, err = cli(["render", "--scene", good_output, "--quiet", "--out", nested], capsys)
    assert rc == 0, err
    user_error(recon(data, good_output), capsys, "renders_again/", "another voxeltto command", "untouched",
               watch=[good_output])
    # export's defaults inside the scene are the scene's own: replaced with it
    nested_files = hashes(nested)
    (tmp_path / "moved").mkdir()
    nested.rename(tmp_path / "moved" / "renders_again")
    for fmt in ("colmap", "splat"):
        rc, _, err = cli(["export", "--scene", good_output, "--format", fmt], capsys)
        assert rc == 0, err
    rc, _, err = cli(recon(data, good_output), capsys)
    assert rc == 0, err
    assert is_complete_output(good_output) and not (good_output / "scene.splat").exists()
    assert len(nested_files) > 3


def test_old_output_that_cannot_be_removed_is_named_in_a_warning(good_output, data, capsys, monkeypatch):
    import voxeltto.io.outdir as outdir

    real = os.unlink

    def unlink(p, *a, **k):
        if str(p).endswith("summary.json") and ".out.partial-" in str(p):
            raise PermissionError(errno.EPERM, "Operation not permitted", str(p))
        return real(p, *a, **k)

    monkeypatch.setattr(outdir.os, "unlink", unlink)
    rc, _, err = cli(recon(data, good_output), capsys)
    assert rc == 0, err
    assert "warning:" in err and "could not be removed" in err and "summary.json" in err, err
    left = [p for p in good_output.parent.iterdir() if p.name.startswith(".out.partial-")]
    assert len(left) == 1 and str(left[0]) in err
    assert is_complete_output(good_output)


def test_ctrl_c_just_after_the_swap_says_the_output_was_written(good_output, data, capsys, monkeypatch):
    import signal

    import voxeltto.io.outdir as outdir

    real = outdir._remove_owned

    def interrupted_removal(folder):
        os.kill(os.getpid(), signal.SIGINT)  # arrives inside the swap's critical block: held
        return real(folder)

    monkeypatch.setattr(outdir, "_remove_owned", interrupted_removal)
    old = hashes(good_output)
    rc, _, err = cli(recon(data, good_output), capsys)
    assert rc == 0, err
    assert "interrupted after writing" in err and str(good_output) in err and "Traceback" not in err
    assert is_complete_output(good_output) and hashes(good_output) != old
    assert sorted(p.name for p in good_output.parent.iterdir()) == ["D", "out"]


def test_write_errors_name_the_path_and_the_free_space(good_output, tmp_path, capsys, monkeypatch):
    def full(*a, **k):
        e = OSError(errno.ENOSPC, "No space left on device")
        e.bytes_written = 12_345_678
        raise e

    monkeypatch.setattr("voxeltto.io.splat.atomic_write_bytes", full)
    line = user_error(["export", "--scene", good_output, "--format", "splat", "--out", tmp_path / "a.splat"],
                      capsys, "a.splat", "no space left", "free there", "12.3 MB", "nothing was written",
                      watch=[good_output])
    assert not (tmp_path / "a.splat").exists(), line


def test_messages_say_what_happened(tmp_path, capsys, data, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        from test_reliability import user_error_without_dac_override

        line = user_error_without_dac_override(recon(data, ro), capsys, "read-only", watch=[ro])
        assert "previous output" not in line
    finally:
        ro.chmod(0o755)

    def boom(*a, **k):
        raise OSError(errno.EIO, "I/O error (simulated)")

    monkeypatch.setattr("voxeltto.pipeline.outputs.save_png", boom)
    line = user_error(recon(data, tmp_path / "new"), capsys, "I/O error", "nothing was written")
    assert "previous" not in line and not (tmp_path / "new").exists()


def test_hub_hint_names_the_repository_asked_for():
    from voxeltto.vfm.checkpoint import download_hint

    assert "depth-anything/DA3-SMALL" in download_hint(repo="depth-anything/DA3-SMALL")
    assert "DA3-BASE" not in download_hint(repo="depth-anything/DA3-SMALL")


# ------------------------------------------------------------------------------------------------
# validated before computing
# ------------------------------------------------------------------------------------------------
def test_two_images_with_one_name_fail_before_any_work(tmp_path, views, capsys, monkeypatch):
    save_images(tmp_path / "a", views.images[:2], ["x.png", "y.png"])
    save_images(tmp_path / "b", views.images[2:], ["x.png"])
    _no_model(monkeypatch)
    user_error(["reconstruct", "--weights", "random", "--quiet", "--images", tmp_path / "a" / "x.png",
                tmp_path / "a" / "y.png", tmp_path / "b" / "x.png", "--out", tmp_path / "o"], capsys,
               "same file name", "x.png")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["a\nb.png", " lead.png"])
def test_names_colmap_text_cannot_carry_fail_before_any_work(tmp_path, views, capsys, monkeypatch, name):
    save_images(tmp_path / "im", views.images, [name, "f1.png", "f2.png"])
    _no_model(monkeypatch)
    user_error(["reconstruct", "--weights", "random", "--quiet", "--images", tmp_path / "im",
                "--out", tmp_path / "o"], capsys, "rename the file", repr(name))


def test_ply_with_overflowing_log_scales(good_output, tmp_path, capsys):
    from voxeltto.io.ply import read_ply, write_ply

    g = read_ply(good_output / "scene.ply")
    g.scales[:3] = float(torch.exp(torch.tensor(30.0))) * 1e3  # a log-scale of ~36.9
    (tmp_path / "s").mkdir()
    write_ply(tmp_path / "s" / "scene.ply", g)
    raw = (tmp_path / "s" / "scene.ply").read_bytes()
    for argv in (["export", "--scene", tmp_path / "s", "--format", "splat", "--out", tmp_path / "x.splat"],
                 ["render", "--scene", tmp_path / "s", "--cameras", good_output / "cameras.json", "--quiet",
                  "--out", tmp_path / "r"]):
        user_error(argv, capsys, "3 of", "log-scales above 30", watch=[tmp_path / "s"])
    assert (tmp_path / "s" / "scene.ply").read_bytes() == raw
    assert not (tmp_path / "x.splat").exists() and not (tmp_path / "r").exists()


def test_info_refuses_a_negative_rank(capsys):
    rc, out, err = cli(["info", "--preset", "tiny", "--lora-rank", "-1"], capsys)
    one_line_user_error(rc, err, ["--lora-rank", "positive"])
    assert "-" not in out


# ------------------------------------------------------------------------------------------------
# security
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["depth_file_path", "mask_path"])
def test_camera_file_paths_stay_inside_their_folder(tmp_path, key, monkeypatch):
    from voxeltto.core.errors import InputError
    from voxeltto.io.nerfstudio import read_transforms

    secret = tmp_path / "secret.png"
    secret.write_bytes(b"not yours")
    d = tmp_path / "ds"
    d.mkdir()
    frame = {"file_path": "images/a.png", "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                                [0, 0, 0, 1]], key: "../secret.png"}
    (d / "transforms.json").write_text(json.dumps({"fl_x": 50, "fl_y": 50, "cx": 32, "cy": 24, "w": 64,
                                                   "h": 48, "frames": [frame]}))
    opened = []
    real_open = open

    def spy(p, *a, **k):
        opened.append(str(p))
        return real_open(p, *a, **k)

    monkeypatch.setattr("builtins.open", spy)
    with pytest.raises(InputError, match="outside the folder"):
        read_transforms(d / "transforms.json")
    assert not any("secret" in p for p in opened)
    frame[key] = "depth/a.png"  # inside: accepted
    (d / "transforms.json").write_text(json.dumps({"fl_x": 50, "fl_y": 50, "cx": 32, "cy": 24, "w": 64,
                                                   "h": 48, "frames": [frame]}))
    assert read_transforms(d / "transforms.json")[0][0] is not None


def test_viewer_refuses_a_foreign_host_header():
    from voxeltto.core import Gaussians
    from voxeltto.viewer.server import host_allowed, serve_in_thread

    g = Gaussians(torch.zeros(4, 3), torch.tensor([[1.0, 0, 0, 0]] * 4), torch.full((4, 3), 0.1),
                  torch.full((4,), 0.9), torch.rand(4, 1, 3))
    srv, url = serve_in_thread(g)
    try:
        port = srv.server_address[1]

        def get(host):
            req = urllib.request.Request(url + "scene.json", headers={"Host": host})
            try:
                with urllib.request.urlopen(req, timeout=10) as r:
                    return r.status
            except urllib.error.HTTPError as e:
                return e.code

        assert get(f"127.0.0.1:{port}") == 200 and get(f"localhost:{port}") == 200
        assert get(f"evil.example:{port}") == 403 and get("127.0.0.1:1") == 403
    finally:
        srv.shutdown()
    assert host_allowed("192.168.1.5:8000", "0.0.0.0", 8000)
    assert not host_allowed("rebind.attacker.example:8000", "0.0.0.0", 8000)
    assert not host_allowed(None, "127.0.0.1", 8000)


def test_an_output_another_live_process_is_writing_into_is_refused(good_output, data, capsys):
    live = good_output / (owned_name("scene.splat", "tmp", os.getppid()) + ".tmp")  # a live pid
    live.write_bytes(b"being written")
    user_error(recon(data, good_output), capsys, "being written by another voxeltto process",
               str(os.getppid()), watch=[good_output])
