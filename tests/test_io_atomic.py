"""Atomic writes leave the old file (or nothing) when the write fails."""

from __future__ import annotations

import pytest

from voxeltto.io.atomic import atomic_path, atomic_write_text


def test_atomic_write_replaces(tmp_path):
    p = tmp_path / "sub" / "a.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert [x.name for x in p.parent.iterdir()] == ["a.txt"]  # no temp files left


def test_failed_write_keeps_previous_file(tmp_path):
    p = tmp_path / "scene.ply"
    atomic_write_text(p, "good")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash mid-write")
    assert p.read_text() == "good"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["scene.ply"]
