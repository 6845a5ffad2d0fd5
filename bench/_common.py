"""Helpers shared by the bench scripts (run as ``python bench/<stage>.py``): timing and peak memory."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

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


def add_held_out_args(ap) -> None:
    """The held-out scene set's flags (:func:`held_out_scenes`)."""
    ap.add_argument("--pathtraced", help="folder of path-traced scenes (scripts/make_pathtraced.py)")
    ap.add_argument("--procedural", default="room:2,object:2,outdoor:2", help="kind:count,...")
    ap.add_argument("--seed-base", type=int, default=9100, help="procedural seeds (unseen in training)")
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--threads", type=int, default=1)


def held_out_scenes(args):
    """(name, input views, test views) of the held-out scenes: every path-traced scene of
    ``--pathtraced`` (its input / test split), then ``--procedural`` kind:count scenes at seeds
    from ``--seed-base`` (16 video frames of ``--size`` px, even input, odd test)."""
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views
    from voxeltto.data.views import Views

    if args.pathtraced:
        for d in sorted(p for p in Path(args.pathtraced).iterdir() if (p / "views.safetensors").is_file()):
            v = Views.load(d / "views.safetensors")
            ii = v.meta.get("input_views") or list(range(0, len(v), 2))
            tt = v.meta.get("test_views") or list(range(1, len(v), 2))
            yield f"pt/{d.name}", v.select([int(i) for i in ii]), v.select([int(i) for i in tt])
    for k, part in enumerate(p for p in args.procedural.split(",") if p):
        kind, cnt = part.split(":")
        for j in range(int(cnt)):
            seed = args.seed_base + 1000 * k + j
            sc = make_scene(seed, kind)
            v = render_views(sc, make_trajectory(sc, 16, "video", args.size, args.size, seed=seed))
            yield f"proc/{kind}_{seed}", v.select(list(range(0, 16, 2))), v.select(list(range(1, 16, 2)))
