"""Configs as data: dataclasses with named presets, JSON/YAML round trips and dotted overrides.

Every stage defines its config as a dataclass deriving from :class:`Config`; nested configs are
fields whose type is another ``Config``. Unknown keys are errors (a typo must not be ignored).

    @register_preset("tiny")
    def _tiny() -> HeadConfig: ...

    cfg = HeadConfig.preset("tiny").override(["unet.channels=[16,32]"])
    cfg.save("head.yaml"); HeadConfig.load("head.yaml") == cfg
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import os
import tempfile
import textwrap
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import yaml

from voxeltto.core.errors import ConfigError

__all__ = ["Config", "register_preset", "ConfigError", "field_docs"]

C = TypeVar("C", bound="Config")
_PRESETS: dict[type, dict[str, Callable[[], Config]]] = {}


def field_docs(cls: type) -> dict[str, str]:
    """{field: its docstring} of a dataclass: the string literal right under each field, the one way
    fields are documented (the docstrings of base classes too; whitespace collapsed)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body
        for node, nxt in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def register_preset(name: str):
    """Decorator registering a zero-argument factory as preset ``name`` of its return type."""

    def deco(fn: Callable[[], C]) -> Callable[[], C]:
        cls = typing.get_type_hints(fn)["return"]
        _PRESETS.setdefault(cls, {})[name] = fn
        return fn

    return deco


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Coerce a JSON/YAML value to the annotated type ``tp`` (recursively)."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if isinstance(tp, type) and issubclass(tp, Config):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return tp.from_dict(value, _where=where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: {value!r} matches none of {args}")
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        inner = args[0] if args else Any
        out = [_convert(inner, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        _, vt = typing.get_args(tp) or (Any, Any)
        return {k: _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{where}: {value!r} is not one of {typing.get_args(tp)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


@dataclasses.dataclass
class Config:
    """Base class of all configs."""

    # -- dict / file round trips -----------------------------------------------------------
    def check_choices(self) -> None:
        """:class:`ConfigError` naming the field unless every ``Literal`` field holds one of its
        choices (the one check of choices; a config's ``__post_init__`` calls it)."""
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            tp = hints[f.name]
            args = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)
            lits = [a for a in args if typing.get_origin(a) is typing.Literal]
            if not lits:
                continue
            choices = tuple(c for a in lits for c in typing.get_args(a))
            value = getattr(self, f.name)
            if value not in choices and not (value is None and type(None) in args):
                raise ConfigError(f"{f.name} must be one of {choices}, got {value!r}", param=f.name)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Config):
                v = v.to_dict()
            elif isinstance(v, list | tuple):  # lists of nested configs too (e.g. dataset specs)
                v = [x.to_dict() if isinstance(x, Config) else x for x in v]
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any], *, _where: str | None = None) -> C:
        where = _where or cls.__name__
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(names)}")
        kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in data.items()}
        try:
            return cls(**kwargs)
        except TypeError as e:  # missing required fields
            raise ConfigError(f"{where}: {e}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @classmethod
    def from_json(cls: type[C], text: str) -> C:
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_yaml(cls: type[C], text: str) -> C:
        return cls.from_dict(yaml.safe_load(text) or {})

    def dumps(self, path: str | Path = "config.yaml") -> str:
        """The text :meth:`save` writes to ``path``: JSON for a ``.json`` suffix, else YAML."""
        return self.to_json() if Path(path).suffix == ".json" else self.to_yaml()

    def save(self, path: str | Path) -> None:
        """Write :meth:`dumps` to ``path`` atomically (a temporary file beside it, then a rename).

        core imports nothing from io; this is the small subset of ``voxeltto.io.atomic`` a config
        needs (the temporary name follows its ``.NAME.tmp-PID-XXXX.tmp`` pattern, so a killed
        writer's leftover is recognised by ``voxeltto.io.outdir.clean_stale``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}-", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(self.dumps(path))
                f.flush()
                os.fsync(f.fileno())
            umask = os.umask(0o022)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    @classmethod
    def load(cls: type[C], path: str | Path) -> C:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            text = path.read_text(encoding="utf-8")
            return cls.from_json(text) if path.suffix == ".json" else cls.from_yaml(text)
        except UnicodeDecodeError as e:
            raise ConfigError(f"{path}: not a text file ({e})") from None
        except (json.JSONDecodeError, yaml.YAMLError) as e:
            raise ConfigError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'}: {e}") \
                from None

    # -- presets and overrides ---------------------------------------------------------------
    @classmethod
    def presets(cls) -> list[str]:
        return sorted(_PRESETS.get(cls, {}))

    @classmethod
    def preset(cls: type[C], name: str) -> C:
        table = _PRESETS.get(cls, {})
        if name not in table:
            raise ConfigError(f"unknown {cls.__name__} preset {name!r}; available: {sorted(table)}")
        return table[name]()

    def replace(self: C, **changes: Any) -> C:
        return dataclasses.replace(self, **changes)

    def override(self: C, items: list[str] | dict[str, Any]) -> C:
        """New config with dotted overrides applied: ``["train.lr=1e-4", "head.n=2"]``.

        Values are parsed as YAML scalars/lists (``1e-4``, ``true``, ``[1,2]``, ``null``).
        """
        if isinstance(items, dict):
            pairs = list(items.items())
        else:
            pairs = []
            for item in items:
                if "=" not in item:
                    raise ConfigError(f"override {item!r} must look like key.sub=value")
                k, v = item.split("=", 1)
                pairs.append((k.strip(), yaml.safe_load(v)))
        data = self.to_dict()
        for key, value in pairs:
            node = data
            parts = key.split(".")
            for p in parts[:-1]:
                if not isinstance(node, dict) or p not in node:
                    raise ConfigError(f"override {key!r}: no field {p!r}")
                node = node[p]
            if not isinstance(node, dict) or parts[-1] not in node:
                raise ConfigError(f"override {key!r}: no field {parts[-1]!r}")
            node[parts[-1]] = value
        return type(self).from_dict(data)
