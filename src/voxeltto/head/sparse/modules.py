"""Sparse-conv layers: one weight layout, the backend picked from the input tensor."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from . import torch_backend
from .tensor import SparseTensor

__all__ = ["SubMConv3d", "DownConv3d", "UpConv3d", "SparseLinear", "SparseLayerNorm", "SparseGELU"]


def _ops(x: SparseTensor):
    if x.backend == "spconv":
        from . import spconv_backend

        return spconv_backend
    return torch_backend


class _SparseConv(nn.Module):
    """Weight (C_out, k, k, k, C_in) as spconv stores it; bias (C_out,) or None."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool = True) -> None:
        super().__init__()
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        k = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, k, k, k, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        fan_in = in_channels * kernel_size**3
        nn.init.normal_(self.weight, std=math.sqrt(2.0 / fan_in))  # He init for the GELU stacks

    def _check(self, x: SparseTensor) -> None:
        if x.feats.shape[1] != self.in_channels:
            raise ValueError(
                f"{type(self).__name__} expects {self.in_channels} channels, got {x.feats.shape[1]}"
            )

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, k={self.kernel_size}, bias={self.bias is not None}"


class SubMConv3d(_SparseConv):
    """Submanifold k x k x k conv: the output lives on the input's voxels."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True) -> None:
        if kernel_size % 2 != 1:
            raise ValueError(f"submanifold kernels must be odd, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        return _ops(x).subm_conv3d(x, self.weight, self.bias)


class DownConv3d(_SparseConv):
    """k2/s2 conv onto unique(floor(c / 2)): halves resolution without dilating the set."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__(in_channels, out_channels, 2, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        return _ops(x).down_conv3d(x, self.weight, self.bias)


class UpConv3d(_SparseConv):
    """The inverse of :class:`DownConv3d`: back onto exactly the finer set ``target``."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__(in_channels, out_channels, 2, bias)
        nn.init.normal_(self.weight, std=math.sqrt(2.0 / in_channels))  # one parent per child

    def forward(self, x: SparseTensor, target: SparseTensor) -> SparseTensor:
        self._check(x)
        return _ops(x).inverse_conv3d(x, self.weight, self.bias, target)


class SparseLinear(nn.Linear):
    """Per-voxel linear layer (a 1x1x1 conv)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseLayerNorm(nn.LayerNorm):
    """Per-voxel LayerNorm: unlike BatchNorm it does not depend on the voxel count or mode."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseGELU(nn.GELU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


def dense_reference(x: SparseTensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """Submanifold conv through a dense ``conv3d`` (tests only; one scene, small grids)."""
    c = x.coords[:, 1:]
    lo = c.min(0).values
    c = c - lo
    ext = (c.max(0).values + 1).tolist()
    k = weight.shape[1]
    dense = x.feats.new_zeros(1, x.feats.shape[1], *ext)
    dense[0, :, c[:, 0], c[:, 1], c[:, 2]] = x.feats.t()
    out = torch.nn.functional.conv3d(dense, weight.permute(0, 4, 1, 2, 3), bias, padding=k // 2)
    return out[0, :, c[:, 0], c[:, 1], c[:, 2]].t()
