"""Ctrl-C at random moments of real ``reconstruct``, ``render`` and ``train`` processes.

Each command runs once to its end to time it, then again with SIGINT sent at random moments
from 0.1 s after the start (the CLI installs its handler within the first ~50 ms, before it
imports torch) to past its end, into a folder that holds an earlier output of the same command.
Every run must end in one of two ways, without a traceback:

* exit 130 and one line saying it was interrupted, the earlier output byte-identical and nothing
  else left beside it;
* exit 0, the new output complete (it finished, or "interrupted after writing OUT").

The commands are the real ones, with the tiny preset and random weights (the compiled renderer
included); the random moments are seeded.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_reliability import H, W, hashes, save_images
from voxeltto.io.outdir import MANIFEST

N_MOMENTS = 20
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _cmd(*argv) -> list[str]:
    return [sys.executable, "-m", "voxeltto.cli.main", *map(str, argv)]


def _run(argv, timeout=300):
    p = subprocess.run(_cmd(*argv), capture_output=True, text=True, env=ENV, timeout=timeout)
    assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    from voxeltto.data import procedural_views
    from voxeltto.io.cameras_json import write_cameras_json

    root = tmp_path_factory.mktemp("interrupts")
    v = procedural_views(11, n_views=3, height=H, width=W, kind="room")
    names = save_images(root / "D" / "images", v.images)
    write_cameras_json(root / "D" / "cameras.json", v.cameras, names)
    return root


def _commands(base: Path):
    d = base / "D"
    return {
        "reconstruct": lambda out: ["reconstruct", "--weights", "random", "--preset", "tiny", "--quiet",
                                    "--no-report", "--images", d / "images", "--cameras", d / "cameras.json",
                                    "--tto-steps", "3", "--out", out],
        "render": lambda out: ["render", "--scene", base / "scene", "--trajectory", "orbit", "--frames", "40",
                               "--quiet", "--out", out],
        "train": lambda out: ["train", "toy", "optim.steps=12", "optim.warmup_steps=1", "run.val_every=0",
                              "run.progress=false", "run.ckpt_every=4", f"run.out_dir={out}"],
    }


def _valid_train_run(out: Path) -> bool:
    latest = (out / "checkpoints" / "latest").read_text().strip()
    return (out / "checkpoints" / latest / "meta.json").is_file()


def _complete(kind: str, out: Path) -> bool:
    if kind == "train":
        return _valid_train_run(out)
    man = json.loads((out / MANIFEST).read_text())
    present = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} - {MANIFEST}
    return present == set(man["files"]) and present


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["reconstruct", "render", "train"])
def test_ctrl_c_at_random_moments(base, kind):
    cmds = _commands(base)
    if not (base / "scene").exists():
        _run(cmds["reconstruct"](base / "scene"))
    prev = base / f"{kind}_prev"
    t0 = time.perf_counter()
    _run(cmds[kind](prev))  # an earlier output of the same command, and the command's duration
    duration = time.perf_counter() - t0
    old = hashes(prev)
    rng = random.Random(34 + len(kind))
    moments = sorted(rng.uniform(0.1, duration * 1.05) for _ in range(N_MOMENTS))
    outcomes = {"interrupted": 0, "written": 0}
    for k in range(0, N_MOMENTS, 2):  # two at a time (2 cores)
        jobs = []
        for j, t in enumerate(moments[k:k + 2]):
            case = base / f"{kind}_{k + j}"
            out = case / "out"
            case.mkdir()
            shutil.copytree(prev, out, symlinks=True)
            p = subprocess.Popen(_cmd(*cmds[kind](out)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env=ENV)
            jobs.append((p, t, out, time.perf_counter()))
        for p, t, out, started in jobs:
            time.sleep(max(0.0, started + t - time.perf_counter()))
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            _, err = p.communicate(timeout=300)
            lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("warning:", "note:"))]
            where = f"{kind} at {t:.2f} s of {duration:.2f} s: rc {p.returncode}\n{err}"
            assert "Traceback" not in err and "internal error" not in err, where
            assert p.returncode in (0, 130), where
            if p.returncode == 130:
                assert len(lines) == 1 and "interrupted" in lines[0], where
                if kind == "train":  # resumable: what it had written is a valid run
                    assert _valid_train_run(out), where
                else:
                    now = {Path(f).relative_to(out): h for f, h in hashes(out).items()}
                    assert now == {Path(f).relative_to(prev): h for f, h in old.items()}, where
                assert sorted(x.name for x in out.parent.iterdir()) == ["out"], where
                outcomes["interrupted"] += 1
            else:
                assert _complete(kind, out), where
                assert all(("interrupted after writing" in ln) for ln in lines if "interrupted" in ln), where
                outcomes["written"] += 1
    assert outcomes["interrupted"] >= N_MOMENTS // 2, outcomes


SWALLOWED = r"""
import signal, time
from voxeltto.core import interrupts
interrupts.install("t")
interrupts.running()
class D:
    def __del__(self):  # the handler's KeyboardInterrupt raised here cannot propagate
        signal.raise_signal(signal.SIGINT)
try:
    D()
    for _ in range(200):
        time.sleep(0.01)
    print("not interrupted")
except KeyboardInterrupt:
    print("interrupted", interrupts.requested())
"""


def test_an_interrupt_swallowed_as_unraisable_is_raised_again():
    """Ctrl-C landing where Python cannot raise (a __del__, an at-fork callback: seen once in the
    random-moment test, as an "Exception ignored" traceback) still interrupts, without a traceback."""
    p = subprocess.run([sys.executable, "-c", SWALLOWED], capture_output=True, text=True, timeout=60)
    assert p.stdout.strip() == "interrupted True", (p.stdout, p.stderr)
    assert "Traceback" not in p.stderr and "Exception ignored" not in p.stderr, p.stderr


FINALIZER_AFTER_INTERRUPT = r"""
import gc, signal, sys
from voxeltto.core import interrupts
interrupts.install("t")
interrupts.running()
class Half:  # a finalizer that fails on an object an interrupt left half-built (llvmlite's ObjectRef)
    def __del__(self):
        del self.handle
class Before:
    def __del__(self):
        raise AttributeError("before the interrupt: reported")
b = Before(); del b; gc.collect()
try:
    h = Half()
    signal.raise_signal(signal.SIGINT)
except KeyboardInterrupt:
    del h
    gc.collect()
    print("interrupted", interrupts.requested())
"""


def test_finalizer_errors_after_an_interrupt_are_not_printed():
    """Ctrl-C during numba's first compile left its compiler objects half-built; their finalizers
    printed "Exception ignored ... AttributeError" under the one interrupted line. After an
    interrupt such errors are dropped; before it they are reported as usual."""
    p = subprocess.run([sys.executable, "-c", FINALIZER_AFTER_INTERRUPT], capture_output=True, text=True,
                       timeout=60)
    assert p.stdout.strip() == "interrupted True", (p.stdout, p.stderr)
    assert "before the interrupt: reported" in p.stderr  # the hook still reports the others
    assert "self.handle" not in p.stderr and p.stderr.count("Exception ignored") == 1, p.stderr
