"""Wall-clock timing of named stages: the one timer of the project (pipeline, eval and bench).

    timer = StageTimer()
    with timer("predict"):
        ...
    timer.times  # {"predict": seconds}; a repeated name accumulates

:class:`ModuleTimer` feeds one from forward hooks of groups of ``nn.Module`` s (the evaluation's
per-module runtime breakdown); :func:`median_time` is the benchmarks' repeat-and-take-the-median.

On CUDA, pass ``sync=True`` (or call :meth:`StageTimer.cuda`) so each stage ends after the GPU work
it queued: without it a stage would time only the kernel launches.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable, Iterator

import torch
from torch import nn

__all__ = ["ModuleTimer", "StageTimer", "median_time"]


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


class ModuleTimer:
    """Inclusive wall time of groups of sub-modules, from forward pre/post hooks, kept in a
    :class:`StageTimer` (one stage per group).

    ``with timer.active(): ...`` records; :meth:`take` returns {group: seconds} and resets.
    Hooks stay installed only while active.
    """

    def __init__(self, groups: dict[str, list[nn.Module]], cuda: bool = False) -> None:
        self.groups = groups
        self.cuda = cuda
        self.stages = StageTimer(sync=cuda)
        self._starts: dict[int, list[float]] = {}

    @property
    def times(self) -> dict[str, float]:
        return self.stages.times

    def _pre(self, mod, args) -> None:
        self._starts.setdefault(id(mod), []).append(self.stages._now())

    def _post_for(self, name: str):
        def post(mod, args, out) -> None:
            st = self._starts.get(id(mod))
            if st:
                self.stages.add(name, self.stages._now() - st.pop())

        return post

    @contextlib.contextmanager
    def active(self) -> Iterator[ModuleTimer]:
        handles = []
        for name, mods in self.groups.items():
            post = self._post_for(name)
            for m in mods:
                handles.append(m.register_forward_pre_hook(self._pre))
                handles.append(m.register_forward_hook(post))
        try:
            yield self
        finally:
            for h in handles:
                h.remove()
            self._starts.clear()

    def take(self) -> dict[str, float]:
        t, self.stages.times = self.stages.times, {}
        return t


def median_time(fn: Callable[[], object], repeat: int, reduce: Callable = statistics.median) -> float:
    """Median (or ``reduce``, e.g. ``min``) wall time of ``repeat`` calls of ``fn`` after one warm-up
    call (kernels, allocator)."""
    fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(reduce(ts))
