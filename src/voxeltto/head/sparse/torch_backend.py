"""Pure-PyTorch sparse 3D convolutions: the reference implementation and the CPU default.

Weights use spconv's layout, (C_out, k, k, k, C_in) indexed by the (x, y, z) kernel offset, so
a checkpoint moves between backends unchanged. Dense equivalents (checked in the tests):

* submanifold k3: ``F.conv3d(dense, W.permute(0, 4, 1, 2, 3), padding=1)`` at the active sites,
* k2/s2 down: ``F.conv3d(..., stride=2)`` at the parents ``floor(c / 2)``,
* k2 inverse: ``F.conv_transpose3d(..., W.permute(4, 0, 1, 2, 3), stride=2)`` at the children.

Every output row receives at most one term per kernel offset, so the ``index_add_`` scatters
never collide: results are deterministic on CPU and GPU.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor

from .tensor import SparseTensor

__all__ = ["subm_conv3d", "down_conv3d", "inverse_conv3d", "coord_keys"]


def coord_keys(coords: Tensor, lo: Tensor, ext: Tensor) -> Tensor:
    """Row-major int64 keys of (V, 4) coords inside the box [lo, lo + ext)."""
    c = coords - lo
    if float(ext.double().prod()) >= 2.0**62:
        raise ValueError("sparse grid too large for int64 keys")
    return ((c[:, 0] * ext[1] + c[:, 1]) * ext[2] + c[:, 2]) * ext[3] + c[:, 3]


def _neighbour_maps(x: SparseTensor, k: int) -> list[tuple[Tensor, Tensor]]:
    """Per kernel offset (x, y, z order): (out rows, in rows) with in = out + offset."""
    key = ("subm", x.stride, k)
    if key in x.cache:
        return x.cache[key]
    c = x.coords
    r = k // 2
    lo = c.min(0).values - torch.tensor([0, r, r, r], device=c.device)
    ext = c.max(0).values + torch.tensor([1, r + 1, r + 1, r + 1], device=c.device) - lo
    keys = coord_keys(c, lo, ext)
    skeys, perm = torch.sort(keys)
    rows = torch.arange(len(c), device=c.device)
    maps = []
    for d in itertools.product(range(-r, r + 1), repeat=3):
        off = torch.tensor([0, *d], device=c.device)
        q = coord_keys(c + off, lo, ext)
        pos = torch.searchsorted(skeys, q).clamp_max(len(skeys) - 1)
        hit = skeys[pos] == q
        maps.append((rows[hit], perm[pos[hit]]))
    x.cache[key] = maps
    return maps


def subm_conv3d(x: SparseTensor, weight: Tensor, bias: Tensor | None) -> SparseTensor:
    """Submanifold conv (output sites = input sites). weight: (C_out, k, k, k, C_in)."""
    k = weight.shape[1]
    w = weight.reshape(weight.shape[0], k**3, weight.shape[-1])
    out = x.feats.new_zeros(len(x), weight.shape[0])
    for i, (o, n) in enumerate(_neighbour_maps(x, k)):
        if len(o):
            out = out.index_add(0, o, x.feats[n] @ w[:, i].t())
    if bias is not None:
        out = out + bias
    return x.replace(out)


def _parent_map(x: SparseTensor) -> tuple[Tensor, Tensor, Tensor]:
    """Coarse coords (sorted), each fine voxel's parent row and its child offset id (0..7)."""
    key = ("down", x.stride)
    if key in x.cache:
        return x.cache[key]
    c = x.coords
    parent = torch.cat([c[:, :1], torch.div(c[:, 1:], 2, rounding_mode="floor")], 1)
    rem = torch.remainder(c[:, 1:], 2)
    offset = (rem[:, 0] * 2 + rem[:, 1]) * 2 + rem[:, 2]
    lo = parent.min(0).values
    ext = parent.max(0).values + 1 - lo
    uniq, inv = torch.unique(coord_keys(parent, lo, ext), sorted=True, return_inverse=True)
    coarse = torch.zeros(len(uniq), 4, dtype=c.dtype, device=c.device)
    coarse[inv] = parent
    x.cache[key] = (coarse, inv, offset)
    return coarse, inv, offset


def down_conv3d(x: SparseTensor, weight: Tensor, bias: Tensor | None) -> SparseTensor:
    """k2/s2 conv onto the parent set unique(floor(c / 2)). weight: (C_out, 2, 2, 2, C_in)."""
    coarse, inv, offset = _parent_map(x)
    w = weight.reshape(weight.shape[0], 8, weight.shape[-1])
    out = x.feats.new_zeros(len(coarse), weight.shape[0])
    for i in range(8):
        sel = (offset == i).nonzero().squeeze(1)
        if len(sel):
            out = out.index_add(0, inv[sel], x.feats[sel] @ w[:, i].t())
    if bias is not None:
        out = out + bias
    return SparseTensor(out, coarse, x.stride * 2, x.backend, x.cache)


def inverse_conv3d(
    x: SparseTensor, weight: Tensor, bias: Tensor | None, target: SparseTensor
) -> SparseTensor:
    """Inverse of :func:`down_conv3d` onto exactly ``target``'s voxels (the set it came from).

    weight: (C_out, 2, 2, 2, C_in); out[c] = W[:, offset(c)] @ x[parent(c)].
    """
    coarse, inv, offset = _parent_map(target)
    if len(coarse) != len(x):
        raise ValueError("inverse_conv3d: input is not the downsampled set of target")
    w = weight.reshape(weight.shape[0], 8, weight.shape[-1])
    out = x.feats.new_zeros(len(target), weight.shape[0])
    for i in range(8):
        sel = (offset == i).nonzero().squeeze(1)
        if len(sel):
            out = out.index_add(0, sel, x.feats[inv[sel]] @ w[:, i].t())
    if bias is not None:
        out = out + bias
    return target.replace(out)
