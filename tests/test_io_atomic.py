"""Atomic writes leave the old file (or nothing) when the write fails."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voxeltto.io.atomic import atomic_path, atomic_write_text, owned_name, parse_owned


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


# -- owned names: what a later run may remove ----------------------------------------------------
_BASES = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="/\x00"), min_size=1,
                 max_size=30)


@settings(max_examples=300, deadline=None)
@given(base=_BASES, kind=st.sampled_from(["partial", "old", "tmp"]), pid=st.integers(1, 2 ** 31))
def test_owned_names_parse_back_and_a_changed_character_does_not(base, kind, pid):
    name = owned_name(base, kind, pid)
    assert parse_owned(name, (kind,)) == (base, kind, pid)
    assert parse_owned(name + ".tmp", (kind,)) == (base, kind, pid)
    assert parse_owned(name, tuple({"partial", "old", "tmp"} - {kind})) is None
    for i in (len(name) - 1, len(name) - 12, len(name) - 15):  # the check, the random part, the pid
        c = name[i]
        forged = name[:i] + ("1" if c != "1" else "2") + name[i + 1:]
        assert parse_owned(forged, (kind,)) is None, forged


@settings(max_examples=300, deadline=None)
@given(name=st.text(min_size=0, max_size=60))
def test_names_a_user_picks_are_not_owned(name):
    assert parse_owned(name, ("partial", "old", "tmp")) is None


@pytest.mark.parametrize("name", [".draft.tmp-99999-a", ".partial-mine", ".newout.old-99999-mybackup",
                                  ".out.partial-123-abc", ".scene.ply.tmp-4242-xyz.tmp"])
def test_the_lookalikes_of_the_reliability_report_are_not_owned(name):
    assert parse_owned(name, ("partial", "old", "tmp")) is None


def test_a_temporary_file_is_owned_and_removed_on_failure(tmp_path):
    seen = []
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "a.txt") as tmp:
        seen.append(tmp.name)
        assert parse_owned(tmp.name, ("tmp",)).base == "a.txt"
        raise RuntimeError
    assert seen and list(tmp_path.iterdir()) == []
