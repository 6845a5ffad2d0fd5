"""Wall-clock timing of named stages: the one timer of the project (pipeline, eval and bench).

    timer = StageTimer()
    with timer("predict"):
        ...
    timer.times  # {"predict": seconds}; a repeated name accumulates

On CUDA, pass ``sync=True`` (or call :meth:`StageTimer.cuda`) so each stage ends after the GPU work
it queued: without it a stage would time only the kernel launches.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import torch

__all__ = ["StageTimer"]


class StageTimer:
    """Wall time per named stage: ``with timer("vfm"): ...``; repeated names accumulate."""

    def __init__(self, sync: bool = False) -> None:
        self.times: dict[str, float] = {}
        self.sync = sync

    @classmethod
    def cuda(cls, device: str | torch.device) -> StageTimer:
        """A timer that synchronises CUDA when ``device`` is a CUDA device."""
        return cls(sync=torch.device(device).type == "cuda")

    def _now(self) -> float:
        if self.sync and torch.cuda.is_available():
            torch.cuda.synchronize()
        return time.perf_counter()

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = self._now()
        try:
            yield
        finally:
            self.add(name, self._now() - t0)

    def add(self, name: str, seconds: float) -> None:
        """Add ``seconds`` to stage ``name``."""
        self.times[name] = self.times.get(name, 0.0) + float(seconds)

    def merge(self, sub: dict[str, float] | None, parent: str) -> None:
        """Add finer times measured elsewhere ({name: seconds}) as ``parent.name``."""
        for k, v in (sub or {}).items():
            self.add(f"{parent}.{k}", v)

    def rounded(self, digits: int = 4) -> dict[str, float]:
        """The times rounded (summary.json's ``timings_s``)."""
        return {k: round(v, digits) for k, v in self.times.items()}
