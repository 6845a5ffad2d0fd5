"""Helpers shared by the bench scripts (run as ``python bench/<stage>.py``): timing and peak memory."""

from __future__ import annotations

import os
import sys
import threading
import time

import torch

from voxeltto.core.timing import median_time  # noqa: F401  (re-exported for the bench scripts)


def rss() -> int:
    """Resident set size of this process (bytes)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def ensure_exact_rss() -> None:
    """Re-exec with a fixed glibc mmap threshold, so freed large tensors leave the resident set
    (glibc otherwise raises the threshold after frees and keeps them in the heap); the CPU
    peak-memory figures are then the live memory of the measured call."""
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") is None and sys.platform.startswith("linux"):
        env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536")
        os.execve(sys.executable, [sys.executable, *sys.argv], env)


class PeakMem:
    """Peak memory of the enclosed block above its starting level (bytes): CUDA allocator peak on a
    CUDA device, else the resident set sampled every 2 ms."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.peak = 0

    def __enter__(self) -> PeakMem:
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.base = torch.cuda.memory_allocated()
        else:
            self.base = rss()
            self._max = self.base
            self._stop = False
            self._thread = threading.Thread(target=self._poll, daemon=True)
            self._thread.start()
        return self

    def _poll(self) -> None:
        while not self._stop:
            self._max = max(self._max, rss())
            time.sleep(0.002)

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            self.peak = torch.cuda.max_memory_allocated() - self.base
        else:
            self._stop = True
            self._thread.join()
            self.peak = max(self._max, rss()) - self.base
