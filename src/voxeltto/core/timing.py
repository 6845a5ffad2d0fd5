"""Wall-clock timing of named stages: the one timer of the project (pipeline, eval and bench).

    timer = StageTimer()
    with timer("predict"):
        ...
    timer.times  # {"predict": seconds}; a repeated name accumulates

With module groups it also times the forward passes of ``nn.Module`` s (the evaluation's per-module
runtime breakdown); :func:`median_time` is the benchmarks' repeat-and-take-the-median.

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

__all__ = ["StageTimer", "median_time"]


class StageTimer:
    """Wall time per named stage: ``with timer("vfm"): ...``; repeated names accumulate.

    ``groups`` ({stage: [nn.Module, ...]}): while ``with timer.active(): ...`` runs, the forward
    passes of each group's modules are timed into its stage (inclusive wall time, from forward
    pre/post hooks installed only while active); :meth:`take` returns the times and resets them.
    """

    def __init__(self, sync: bool = False, groups: dict[str, list[nn.Module]] | None = None) -> None:
        self.times: dict[str, float] = {}
        self.sync = sync
        self.groups = groups or {}
        self._starts: dict[int, list[float]] = {}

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

    def take(self) -> dict[str, float]:
        """The times so far; the timer starts again from nothing."""
        t, self.times = self.times, {}
        return t

    def _pre(self, mod, args) -> None:
        self._starts.setdefault(id(mod), []).append(self._now())

    def _post_for(self, name: str):
        def post(mod, args, out) -> None:
            st = self._starts.get(id(mod))
            if st:
                self.add(name, self._now() - st.pop())

        return post

    @contextlib.contextmanager
    def active(self) -> Iterator[StageTimer]:
        """Time the module groups' forward passes while inside (the hooks are removed on exit)."""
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
