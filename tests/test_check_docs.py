"""The doc check of ``make lint`` (``scripts/check_docs.py``, run as the script it is): it flags work-log
headings, issue numbers and machine paths, passes citations, colours and relative paths, and the tree
passes it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "check_docs.py"


def _check(*paths: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, paths)], capture_output=True, text=True)


BAD = [
    ("Measured in session 12 against the old kernel.", "work-log heading"),
    ("## Sessions 5-6: training", "work-log heading"),
    ("as issue 34 asks", "issue number"),
    ("see issue #97 for the workaround", "issue number"),
    ("the fix (#12) landed", "issue number"),
    ("figures in /work/main/runs/bench_refine/rows.json", "absolute machine path"),
    ("written to /tmp/rf/out.png", "absolute machine path"),
    ("see research note E.6", "work-area note"),
]
GOOD = [
    "An AnySplat user reports it (https://github.com/InternRobotics/AnySplat/issues/97).",
    "body{color:#222;background:#141414}",
    "voxeltto demo --out demo_out --seed 11",
    "the paper (§ Runtime) states 518 px; 20 TTO steps",
    "data/pathtraced/room_0 and runs/bench/",
]


def test_check_flags_each_line_with_its_rule_and_fails(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("\n".join(["fine"] + [line for line, _ in BAD]) + "\n")
    r = _check(doc)
    assert r.returncode == 1
    out = r.stdout.splitlines()
    assert len(out) == len(BAD), r.stdout
    for k, (line, rule) in enumerate(BAD):
        assert f"doc.md:{k + 2}: {rule}: {line}" in out[k]


@pytest.mark.parametrize("ext", [".md", ".py"])
def test_check_passes_citations_colours_and_relative_paths(tmp_path, ext):
    doc = tmp_path / f"doc{ext}"
    doc.write_text("\n".join(GOOD) + "\n")
    r = _check(doc)
    assert r.returncode == 0 and r.stdout == "", r.stdout


def test_source_tree_passes_the_doc_check():
    r = _check(SCRIPT.parents[1] / "src")
    assert r.returncode == 0, r.stdout
