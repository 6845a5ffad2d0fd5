"""``voxeltto eval`` under torchrun: 2 gloo ranks on the CPU give the same tables as 1 process.

The scenes are spread over the ranks (scene i on rank i mod 2) and gathered on rank 0, which writes
the tables; every number that is not a wall time must equal the single-process run's."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

SCENES = ["room0", "room1", "office0"]
TIME_KEYS = {"seconds", "runtime_s", "timings_s"}


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in TIME_KEYS and "time" not in k.lower()
                and not k.startswith("runtime")}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from voxeltto.data import procedural_views
    from voxeltto.data.datasets import write_replica_copy

    r = tmp_path_factory.mktemp("dist")
    for i, s in enumerate(SCENES):
        views = procedural_views(31 + i, n_views=4, height=28, width=42, kind="room")
        write_replica_copy(views, r / "replica", s)
    return r


def _args(root, out):
    return ["eval", "--dataset", "replica", "--root", str(root / "replica"), "--preset", "tiny",
            "--weights", "random", "--context-views", "3", "--test-views", "1", "--tto-steps", "1",
            "--renderer", "R", "--no-lpips", "--no-figures", "--quiet", "--out", str(out)]


def test_two_gloo_ranks_equal_one_process(root, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONHASHSEED="0")
    one = subprocess.run([sys.executable, "-m", "voxeltto.cli.main", *_args(root, tmp_path / "one")],
                         env=env, capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                          "--nproc_per_node=2", "-m", "voxeltto.cli.main", *_args(root, tmp_path / "two")],
                         env=env, capture_output=True, text=True, timeout=600)
    assert two.returncode == 0, two.stderr[-3000:]
    a = json.loads((tmp_path / "one" / "aggregate.json").read_text())
    b = json.loads((tmp_path / "two" / "aggregate.json").read_text())
    assert _strip(a) == _strip(b)
    ea = json.loads((tmp_path / "one" / "eval.json").read_text())
    eb = json.loads((tmp_path / "two" / "eval.json").read_text())
    assert ea["scenes"] == eb["scenes"] == sorted(SCENES)
    assert (ea["ranks"], eb["ranks"]) == (1, 2)
    for s in SCENES:  # each rank wrote its own scenes' files
        pa = json.loads((tmp_path / "one" / "scenes" / f"{s}.json").read_text())
        pb = json.loads((tmp_path / "two" / "scenes" / f"{s}.json").read_text())
        assert _strip(pa) == _strip(pb)
    csv = [(tmp_path / d / "per_scene.csv").read_text() for d in ("one", "two")]
    assert csv[0] == csv[1]
