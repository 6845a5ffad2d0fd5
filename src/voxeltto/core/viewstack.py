"""Per-view arrays on disk: what a long sequence keeps for every view, out of memory.

    stack = ViewStack(folder, "depth", n=400, shape=(224, 224))
    stack[i] = depth_i                  # (224, 224) tensor: written to folder/depth/000i.npy
    d = stack[i]                        # read back (a fresh CPU tensor)
    ds = stack[[3, 4, 5]]               # (3, 224, 224)
    stack[[3, 4, 5]] = ds               # several at once

A :class:`ViewStack` is indexed like the (N, *shape) tensor it stands for, by an int or a list
of ints (a slice is turned into its list), so code that reads one view, or a few partner views,
at a time runs unchanged on a tensor or on a stack: its memory then holds those views only, not
all N (``bench/long.py``). Reading a view that was never written raises ``KeyError``.

Files: one ``.npy`` per view (numpy's own format, read with ``allow_pickle=False``), written to
a temporary name and renamed, so a view on disk is whole or absent. The folder is the caller's
to create and to remove (a run puts it inside its own staging folder or a temporary directory).
Reads go through ``np.load`` into fresh memory, not a memory map: mapped pages would count in
the process's resident memory for as long as the map lives.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = ["ViewStack", "as_index_list"]

_DTYPES = {torch.float32: np.float32, torch.float64: np.float64, torch.bool: np.bool_, torch.uint8: np.uint8,
           torch.float16: np.float16, torch.int64: np.int64}


def as_index_list(idx: int | slice | Sequence[int] | Tensor, n: int) -> list[int]:
    """View indices (an int, slice, sequence, 1-D integer or bool tensor) as a list; negative
    ints count from n."""
    if isinstance(idx, slice):
        return list(range(n))[idx]
    if isinstance(idx, Tensor):
        if idx.dtype == torch.bool:
            return [int(i) for i in torch.nonzero(idx).reshape(-1)]
        return [int(i) for i in idx.reshape(-1)]
    out = []
    for i in [idx] if isinstance(idx, int) else idx:
        i = int(i)
        if not -n <= i < n:
            raise IndexError(f"view {i} out of range for {n} views")
        out.append(i % n)
    return out


class ViewStack:
    """N per-view arrays of one shape and dtype under ``folder / name`` (module doc)."""

    def __init__(self, folder: str | os.PathLike, name: str, n: int, shape: Sequence[int],
                 dtype: torch.dtype = torch.float32) -> None:
        if dtype not in _DTYPES:
            raise ValueError(f"unsupported dtype {dtype}; one of {sorted(map(str, _DTYPES))}")
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        self.dir = Path(folder) / name
        self.dir.mkdir(parents=True, exist_ok=True)
        self.name, self.n, self.view_shape, self.dtype = name, int(n), tuple(int(s) for s in shape), dtype

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.n, *self.view_shape)

    def __len__(self) -> int:
        return self.n

    def _path(self, i: int) -> Path:
        return self.dir / f"{i:06d}.npy"

    def has(self, i: int) -> bool:
        return self._path(i).exists()

    def _read(self, i: int) -> Tensor:
        p = self._path(i)
        if not p.exists():
            raise KeyError(f"view {i} of {self.name!r} was never written")
        return torch.from_numpy(np.load(p, allow_pickle=False))

    def _write(self, i: int, x: Tensor) -> None:
        x = x.detach().to("cpu", self.dtype)
        if tuple(x.shape) != self.view_shape:
            raise ValueError(f"view {i} of {self.name!r} must be {self.view_shape}, got {tuple(x.shape)}")
        p = self._path(i)
        tmp = p.with_name(p.stem + ".tmp.npy")
        np.save(tmp, x.numpy(), allow_pickle=False)
        os.replace(tmp, p)

    def __getitem__(self, idx) -> Tensor:
        if isinstance(idx, int):
            return self._read(as_index_list(idx, self.n)[0])
        ids = as_index_list(idx, self.n)
        if not ids:
            return torch.zeros((0, *self.view_shape), dtype=self.dtype)
        return torch.stack([self._read(i) for i in ids])

    def __setitem__(self, idx, value: Tensor) -> None:
        if isinstance(idx, int):
            self._write(as_index_list(idx, self.n)[0], value)
            return
        ids = as_index_list(idx, self.n)
        if len(value) != len(ids):
            raise ValueError(f"{len(value)} views given for {len(ids)} indices")
        for i, x in zip(ids, value):
            self._write(i, x)

    def like(self, name: str, dtype: torch.dtype | None = None) -> ViewStack:
        """An empty stack of the same views and shape beside this one."""
        return ViewStack(self.dir.parent, name, self.n, self.view_shape, dtype or self.dtype)

    def nbytes_on_disk(self) -> int:
        return sum(p.stat().st_size for p in self.dir.glob("*.npy"))

    def __repr__(self) -> str:
        return f"ViewStack({str(self.dir)!r}, n={self.n}, shape={self.view_shape}, dtype={self.dtype})"
