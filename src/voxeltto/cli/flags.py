"""Command-line flags made from an options dataclass: one flag per field, so that a new field
cannot be missed by a command (``tests/test_layers.py`` holds commands and options together).

    add_option_flags(parser, ReconstructOptions, RECONSTRUCT_FLAGS)   # --tto-steps, --renderer, ...
    opt = options_from_args(ReconstructOptions, args, RECONSTRUCT_FLAGS)

A field ``tto_steps`` becomes ``--tto-steps`` (dest ``tto_steps``) with the field's type (int,
float, str, ``X | None``; a ``Literal`` gives the choices; ``bool`` a switch, ``--no-NAME`` when it
defaults to True; ``list[X]`` several values), its default, and its docstring
(:func:`voxeltto.core.config.field_docs`) as the help. A :class:`Flag` says what the field does not:
another name, a metavar, words for values (``--depth-refine auto|on|off``), a parser of the text,
a repeatable flag, or that the field is set another way than by a flag.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from voxeltto.core.config import field_docs

__all__ = ["Flag", "add_option_flags", "given_options", "options_from_args"]


@dataclass(frozen=True)
class Flag:
    """How one option field is spelled on the command line, where its defaults do not say it."""

    name: str | None = None
    """The flag without ``--`` (default: the field's name with dashes; ``--no-NAME`` for a switch
    that defaults to True)."""
    metavar: str | None = None
    help: str | None = None
    """Instead of the field's docstring (a negated switch says what the flag does)."""
    note: str | None = None
    """Added after the field's docstring (what only the command line needs said)."""
    choices: list[str] | None = None
    """The values the flag takes (a ``Literal`` field gives its own)."""
    words: dict[str, Any] | None = None
    """CLI word -> field value (the choices of the flag)."""
    parse: Callable[[str], Any] | None = None
    """Turns the flag's text into the field's value (e.g. ``"1,2,3"`` -> ``[1, 2, 3]``)."""
    repeat: bool = False
    """A repeatable flag collecting a list (``--override A --override B``)."""
    skip: bool = False
    """Not a flag: the field is set another way (a config file, another command)."""


def _unwrap(tp: Any) -> tuple[Any, bool]:
    """(the type without ``None``, whether None is allowed)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None  # a required field: the command checks it (it may be optional in some modes)


_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")


def _plain(doc: str) -> str:
    """A docstring as terminal text: Sphinx roles and literals without their markup
    (``:class:`~a.b.C``` -> ``C``, ``:mod:`a.b``` -> ``a.b``, double backticks dropped)."""
    def role(m: re.Match) -> str:
        target = m.group(1)
        return target.rsplit(".", 1)[-1] if m.group(0).split("`", 1)[1].startswith("~") else target

    return _ROLE.sub(role, doc).replace("``", "")


def _help(spec: Flag, doc: str, default: Any, shown: bool) -> str:
    text = " ".join(x for x in (spec.help if spec.help is not None else _plain(doc), spec.note) if x)
    if shown and default not in (None, False, [], ()):
        text += f" (default: {default})"
    return text.replace("%", "%%")


def add_option_flags(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type,
                     flags: dict[str, Flag] | None = None, *, over: str | None = None) -> None:
    """One flag per field of the dataclass ``cls`` (module docstring); ``flags`` by field name.

    over: the flags override another source of the options (e.g. ``"--config"``, a file): a flag
    left out leaves the field to that source (:func:`given_options` returns the flags given), and
    every switch has both spellings (``--densify`` / ``--no-densify``)."""
    flags = flags or {}
    unknown = set(flags) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise TypeError(f"{cls.__name__} has no field(s) {sorted(unknown)}")
    docs, hints = field_docs(cls), typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        spec = flags.get(f.name, Flag())
        if spec.skip:
            continue
        tp, _ = _unwrap(hints[f.name])
        name, kw = _argument(f"{cls.__name__}.{f.name}", f.name, spec, tp, _default(f), docs.get(f.name, ""),
                             over)
        parser.add_argument(f"--{name}", dest=f.name, **({"metavar": spec.metavar} if spec.metavar else {}),
                            **kw)


def _argument(where: str, field: str, spec: Flag, tp: Any, default: Any, doc: str,
              over: str | None) -> tuple[str, dict[str, Any]]:
    """(flag name, add_argument keywords) of one field."""
    name = spec.name or field.replace("_", "-")
    if spec.words is not None:
        word = next(w for w, v in spec.words.items() if v == default)
        return name, {"choices": list(spec.words), "default": word if over is None else argparse.SUPPRESS,
                      "help": _help(spec, doc, None, False) + f" (default: {word})"}
    if tp is bool and over is not None:
        return name, {"action": argparse.BooleanOptionalAction, "default": argparse.SUPPRESS,
                      "help": _help(spec, doc, None, False) + f" (default: {over}'s, else {default})"}
    shown = True
    if tp is bool:
        kw: dict[str, Any] = {"action": "store_false" if default else "store_true", "default": bool(default)}
        if default and spec.name is None:
            name = f"no-{name}"
        shown = False
    elif spec.repeat:
        kw, shown = {"action": "append", "default": list(default or [])}, False
    elif spec.parse is not None:
        kw = {"type": spec.parse, "default": default}
    elif spec.choices is not None:
        kw = {"choices": list(spec.choices), "type": tp, "default": default}
    elif typing.get_origin(tp) is typing.Literal:
        kw = {"choices": list(typing.get_args(tp)), "default": default}
    elif typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        kw = {"nargs": "+", "type": item, "default": default}
    elif tp in (int, float, str):
        kw = {"type": tp, "default": default}
    else:
        raise TypeError(f"{where}: no flag for type {tp!r}; give it a Flag(parse=...) or Flag(skip=True)")
    kw["help"] = _help(spec, doc, default, shown)
    if over is not None:
        kw["default"] = argparse.SUPPRESS
        kw["help"] = kw["help"].replace(" (default: ", f" (default: {over}'s, else ")
    return name, kw


def options_from_args(cls: type, args: argparse.Namespace, flags: dict[str, Flag] | None = None,
                      **values: Any):
    """``cls`` from the parsed flags of :func:`add_option_flags` (words turned into their values);
    ``values`` give the fields that are set another way."""
    flags = flags or {}
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        spec = flags.get(f.name, Flag())
        if spec.skip or f.name in values:
            continue
        v = getattr(args, f.name)
        out[f.name] = spec.words[v] if spec.words is not None else v
    return cls(**out, **values)


def given_options(cls: type, args: argparse.Namespace,
                  flags: dict[str, Flag] | None = None) -> dict[str, Any]:
    """{field: value} of the flags given on the command line (those of
    ``add_option_flags(..., over=...)``), words turned into their values."""
    flags = flags or {}
    out = {}
    for f in dataclasses.fields(cls):
        spec = flags.get(f.name, Flag())
        if not spec.skip and hasattr(args, f.name):
            v = getattr(args, f.name)
            out[f.name] = spec.words[v] if spec.words is not None else v
    return out
