"""The flags made from an options dataclass (``voxeltto.cli.flags``): names, types, help from the
field docstrings, words, negated and repeatable switches, and the errors for what has no flag."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Literal

import pytest

from voxeltto.cli.flags import Flag, add_option_flags, given_options, options_from_args
from voxeltto.core.config import field_docs


@dataclass
class Opts:
    name: str
    """The :class:`~voxeltto.core.Cameras` file, as ``cameras.json``."""
    steps: int = 20
    """Steps."""
    mode: Literal["V", "R"] = "V"
    """Renderer."""
    scale: float | None = None
    """A scale (None: fitted)."""
    verbose: bool = True
    """Print."""
    fast: bool = False
    """Go fast."""
    tags: list[str] = field(default_factory=list)
    """Tags."""
    ids: list[int] | None = None
    """Ids."""
    refine: bool | None = None
    """Refine (None: the preset's)."""


FLAGS = {"verbose": Flag(name="quiet", help="no output"), "tags": Flag(name="tag", repeat=True),
         "refine": Flag(words={"auto": None, "on": True, "off": False})}


def _parser(over=None):
    p = argparse.ArgumentParser()
    add_option_flags(p, Opts, FLAGS, over=over)
    return p


def test_field_docs_read_the_docstrings_under_the_fields():
    docs = field_docs(Opts)
    assert docs["steps"] == "Steps." and docs["scale"] == "A scale (None: fitted)."
    assert set(docs) == {"name", "steps", "mode", "scale", "verbose", "fast", "tags", "ids", "refine"}


def test_flags_parse_back_into_the_options():
    p = _parser()
    assert options_from_args(Opts, p.parse_args(["--name", "x"]), FLAGS) == Opts(name="x")
    args = p.parse_args(["--name", "x", "--steps", "3", "--mode", "R", "--scale", "0.5", "--quiet", "--fast",
                         "--tag", "a", "--tag", "b", "--ids", "1", "2", "--refine", "off"])
    assert options_from_args(Opts, args, FLAGS) == Opts("x", 3, "R", 0.5, False, True, ["a", "b"], [1, 2],
                                                        False)
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "X"])  # the Literal's choices
    helps = {a.dest: a.help for a in p._actions}
    assert helps["name"] == "The Cameras file, as cameras.json."  # Sphinx markup removed
    assert helps["steps"] == "Steps. (default: 20)" and helps["verbose"] == "no output"
    assert helps["refine"].endswith("(default: auto)")


def test_over_a_config_file_only_given_flags_count():
    p = _parser(over="--config")
    assert given_options(Opts, p.parse_args([]), FLAGS) == {}
    got = given_options(Opts, p.parse_args(["--steps", "4", "--no-fast", "--refine", "on"]), FLAGS)
    assert got == {"steps": 4, "fast": False, "refine": True}


def test_unknown_fields_and_types_without_a_flag_are_refused():
    with pytest.raises(TypeError, match="no field"):
        add_option_flags(argparse.ArgumentParser(), Opts, {"nope": Flag()})

    @dataclass
    class Bad:
        table: dict[str, int] = field(default_factory=dict)
        """A table."""

    with pytest.raises(TypeError, match="no flag for type"):
        add_option_flags(argparse.ArgumentParser(), Bad)
    p = argparse.ArgumentParser()
    add_option_flags(p, Bad, {"table": Flag(skip=True)})
    assert "table" not in {a.dest for a in p._actions}
