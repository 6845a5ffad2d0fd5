"""The sparse voxel tensor passed between sparse-conv layers, independent of the backend."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

__all__ = ["SparseTensor", "BACKENDS", "register_mirror", "resolve_backend"]

BACKENDS = ("torch", "spconv")

# backend -> fn(feats, coords, levels): the backend's own tensor mirroring a SparseTensor (its
# ``sp``); a backend module registers it when the package imports it (spconv: ``to_spconv``)
_MIRRORS: dict[str, Callable[[Tensor, Tensor, int], Any]] = {}


def register_mirror(backend: str):
    """Decorator: ``fn(feats, coords, levels)`` builds ``backend``'s mirror in
    :meth:`SparseTensor.from_coords`."""
    def deco(fn):
        _MIRRORS[backend] = fn
        return fn

    return deco


def resolve_backend(name: str, device: torch.device | str) -> str:
    """'auto' -> spconv on CUDA when a CUDA build of it imports, else the pure-PyTorch reference."""
    if name == "auto":
        if torch.device(device).type == "cuda":
            try:
                import spconv.pytorch  # noqa: F401
                from spconv.cppconstants import CPU_ONLY_BUILD
            except ImportError:
                return "torch"
            # the plain `spconv` wheel is CPU-only and refuses CUDA tensors
            return "torch" if CPU_ONLY_BUILD else "spconv"
        return "torch"
    if name not in BACKENDS:
        raise ValueError(f"unknown sparse backend {name!r}; choose one of {BACKENDS + ('auto',)}")
    return name


@dataclass
class SparseTensor:
    """V active voxels of one or more scenes.

    feats: (V, C); coords: (V, 4) int64 ``[batch, x, y, z]`` in this level's grid (level-0 index
    divided by ``stride``, floor); stride: 1, 2, 4, ...; backend: "torch" or "spconv".
    ``cache`` holds rulebooks (neighbour maps, parent maps) shared by every tensor derived from the
    same input, so each level's maps are built once. ``sp`` mirrors the tensor as a
    ``spconv.SparseConvTensor`` on the spconv backend.
    """

    feats: Tensor
    coords: Tensor
    stride: int = 1
    backend: str = "torch"
    cache: dict = field(default_factory=dict)
    sp: Any = None

    def __post_init__(self) -> None:
        if self.coords.dim() != 2 or self.coords.shape[1] != 4:
            raise ValueError(f"coords must be (V, 4) [batch, x, y, z], got {tuple(self.coords.shape)}")
        if self.feats.dim() != 2 or self.feats.shape[0] != self.coords.shape[0]:
            raise ValueError(
                f"feats must be (V, C) with V = {self.coords.shape[0]}, got {tuple(self.feats.shape)}"
            )

    def __len__(self) -> int:
        return self.coords.shape[0]

    def replace(self, feats: Tensor) -> SparseTensor:
        """Same voxels, new features (V, C')."""
        sp = None
        if self.sp is not None:
            sp = self.sp.replace_feature(feats)
            sp._voxeltto_origin = self.sp._voxeltto_origin
        return SparseTensor(feats, self.coords, self.stride, self.backend, self.cache, sp)

    @staticmethod
    def from_coords(feats: Tensor, coords: Tensor, *, backend: str = "auto", levels: int = 8) -> SparseTensor:
        """From level-0 features (V, C) and grid indices (V, 3) (one scene) or (V, 4) with batch.

        ``levels`` bounds how many stride-2 levels the spconv mirror can be downsampled (its
        non-negative grid is shifted by a multiple of 2^levels so parents stay the same).
        """
        if coords.dim() == 2 and coords.shape[1] == 3:
            coords = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
        coords = coords.long()
        backend = resolve_backend(backend, feats.device)
        t = SparseTensor(feats, coords, 1, backend)
        mirror = _MIRRORS.get(backend)
        if mirror is not None:
            t.sp = mirror(feats, coords, levels)
        return t
