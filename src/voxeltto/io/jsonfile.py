"""JSON files in and out: one reader with the input errors every format shares, one atomic writer."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from voxeltto.core.errors import InputError, InputNotFoundError

from .atomic import atomic_write_text

__all__ = ["read_json", "write_json"]


def read_json(path: str | Path, what: str = "file") -> Any:
    """The parsed content of ``path``; :class:`InputNotFoundError` ("{path}: {what} does not
    exist") when it is not a file, :class:`InputError` ("{path}: not valid JSON (...)") when it
    does not parse or is not UTF-8."""
    path = Path(path)
    if not path.is_file():
        raise InputNotFoundError(f"{path}: {what} does not exist")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not valid JSON ({e})") from e


def write_json(path: str | Path, data: Any, *, indent: int = 1) -> None:
    """``data`` as JSON into ``path``, atomically (a reader never sees half a file)."""
    atomic_write_text(Path(path), json.dumps(data, indent=indent))
