"""The exceptions voxeltto raises on purpose, in one hierarchy.

``VoxelTTOError`` is the root. Its ``UserError`` branch is everything the user can fix (a bad
input file or flag, missing weights, an unusable output path, a bad config or checkpoint): the
CLI prints such an error as one line and exits with code 2, without a traceback. Anything else
that escapes a command is a bug and is reported with its traceback.

The user-facing classes also derive from the builtin a caller would naturally catch
(``ValueError`` or ``FileNotFoundError``), so code written against the builtins keeps working.
A plain ``ValueError`` / ``TypeError`` / ``RuntimeError`` raised by voxeltto is an internal check
(a shape or invariant between its own tensors): a bug, not a user mistake.

Warnings the user should see go through one route: ``warnings.warn(msg, VoxelTTOWarning,
stacklevel=2)``.
"""

from __future__ import annotations

__all__ = ["CheckpointError", "ConfigError", "DependencyError", "InputError", "InputNotFoundError",
           "OutputError", "UserError", "VoxelTTOError", "VoxelTTOWarning", "WeightsError"]


class VoxelTTOError(Exception):
    """Root of the errors voxeltto raises deliberately."""


class UserError(VoxelTTOError):
    """A mistake the user can fix; the message says what to change. CLI: one line, exit code 2.

    The parameter at fault or the remedy is given apart from the message: ``param`` (e.g.
    ``"skip_unmatched"``), optionally the ``value`` that helps and ``why`` (e.g. "to ignore
    them"). The text of the error (``str``) then ends "; pass skip_unmatched=True to ignore them";
    the CLI instead names its flag (:func:`voxeltto.cli.main.user_message`: "; pass
    --skip-unmatched to ignore them", or "(--tto-steps)" when no value is suggested) or, without
    such a flag, leaves the remedy out. Library messages speak of parameters and
    the CLI never rewrites them."""

    def __init__(self, message: str = "", *, param: str | None = None, value: object = None,
                 why: str = "") -> None:
        super().__init__(message)
        self.message, self.param, self.value, self.why = message, param, value, why

    def __str__(self) -> str:
        if self.param is None or self.value is None:
            return self.message
        return f"{self.message}; pass {self.param}={self.value!r}" + (f" {self.why}" if self.why else "")


class InputError(UserError, ValueError):
    """An input that cannot be used: image, camera or scene file, or a command-line value."""


class InputNotFoundError(InputError, FileNotFoundError):
    """An input file or folder that does not exist (also a ``FileNotFoundError``)."""


class OutputError(UserError, ValueError):
    """An output path that cannot be written, or that holds files voxeltto did not write."""


class ConfigError(UserError, ValueError):
    """A config that cannot be built: unknown key, wrong type or value, unknown preset."""


class WeightsError(UserError, FileNotFoundError):
    """Model weights that are missing, unreadable or do not fit the model."""


class DependencyError(UserError, ImportError):
    """An optional dependency (a pip extra) that is not installed; the message says what to install
    or how to do without it."""


class CheckpointError(UserError, ValueError):
    """A training checkpoint that is missing, unreadable or does not fit the model being trained."""


class VoxelTTOWarning(UserWarning):
    """A warning voxeltto gives the user (something was skipped, ignored or approximated)."""
