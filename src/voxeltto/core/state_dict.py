"""Strict state-dict matching, written once: what a file holds against what a module expects.

:func:`compare` lists the keys that are missing, unexpected or of another shape; :func:`load_strict`
loads only when that list is empty (optionally letting whole absent parts, such as every ``vfm.*``
key, stay at their initialisation) and otherwise raises :class:`~voxeltto.core.errors.WeightsError`
with the counts and a few examples. Used by the weights loader (:mod:`voxeltto.build`), the DA3
checkpoint reader and training's resume check.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from voxeltto.core.errors import WeightsError

__all__ = ["StateDictReport", "compare", "load_strict"]


@dataclass
class StateDictReport:
    """Keys of a state dict against a module's: missing (module has, file lacks), unexpected (file
    has, module lacks), mismatched (both, other shape: ``"key (file shape) vs model (model shape)"``)."""

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def __str__(self) -> str:
        def head(xs: list[str]) -> str:
            return ", ".join(xs[:8]) + (f" ... (+{len(xs) - 8})" if len(xs) > 8 else "")

        parts = [f"{len(keys)} {label}: {head(keys)}" for label, keys in (
            ("missing key(s)", self.missing), ("unexpected key(s)", self.unexpected),
            ("shape mismatch(es)", self.mismatched)) if keys]
        return "; ".join(parts) or "all keys matched"


def compare(have: dict[str, torch.Tensor | list[int]], want: dict[str, torch.Tensor | list[int]],
            allow_absent_parts: tuple[str, ...] = ()) -> StateDictReport:
    """Compare a file's tensors (or shapes) ``have`` with a module's ``want``. A key of ``want``
    under a prefix in ``allow_absent_parts`` is not missing when ``have`` holds no key under that
    prefix at all (the part is simply not in the file)."""
    def shape(v):
        return tuple(v.shape) if isinstance(v, torch.Tensor) else tuple(v)

    present = {k.split(".", 1)[0] + "." for k in have}
    missing = sorted(k for k in set(want) - set(have)
                     if not (k.startswith(allow_absent_parts) and k.split(".", 1)[0] + "." not in present))
    unexpected = sorted(set(have) - set(want))
    mismatched = sorted(f"{k} {shape(have[k])} vs model {shape(want[k])}"
                        for k in set(have) & set(want) if shape(have[k]) != shape(want[k]))
    return StateDictReport(missing, unexpected, mismatched)


def load_strict(module: nn.Module, sd: dict[str, torch.Tensor], source: str | Path,
                allow_absent_parts: tuple[str, ...] = ()) -> StateDictReport:
    """Load ``sd`` into ``module`` when every key matches (see :func:`compare`), else raise
    :class:`WeightsError` naming ``source``."""
    report = compare(sd, module.state_dict(), allow_absent_parts)
    if not report.ok:
        raise WeightsError(f"{source} does not match this preset: {report}; pass the preset the weights "
                           "were made for")
    module.load_state_dict(sd, strict=False)
    return report
