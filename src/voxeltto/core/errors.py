"""The exceptions voxeltto raises on purpose, in one hierarchy.

``VoxelTTOError`` is the root. Its ``UserError`` branch is everything the user can fix (a bad
input file or flag, missing weights, an unusable output path, a bad config or checkpoint): the
CLI prints such an error as one line and exits with code 2, without a traceback. Anything else
that escapes a command is a bug and is reported with its traceback.

The user-facing classes also derive from the builtin a caller would naturally catch
(``ValueError`` or ``FileNotFoundError``), so code written against the builtins keeps working.
Most library checks still raise a plain ``ValueError`` with a user-facing message; the CLI treats
those as user errors too (see :mod:`voxeltto.cli.main`).
"""

from __future__ import annotations

__all__ = ["CheckpointError", "ConfigError", "InputError", "OutputError", "UserError", "VoxelTTOError",
           "WeightsError"]


class VoxelTTOError(Exception):
    """Root of the errors voxeltto raises deliberately."""


class UserError(VoxelTTOError):
    """A mistake the user can fix; the message says what to change. CLI: one line, exit code 2."""


class InputError(UserError, ValueError):
    """An input that cannot be used: image, camera or scene file, or a command-line value."""


class OutputError(UserError, ValueError):
    """An output path that cannot be written, or that holds files voxeltto did not write."""


class ConfigError(UserError, ValueError):
    """A config that cannot be built: unknown key, wrong type or value, unknown preset."""


class WeightsError(UserError, FileNotFoundError):
    """Model weights that are missing, unreadable or do not fit the model."""


class CheckpointError(UserError, ValueError):
    """A training checkpoint that is missing, unreadable or does not fit the model being trained."""
