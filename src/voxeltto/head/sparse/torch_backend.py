"""Pure-PyTorch sparse 3D convolutions: the reference implementation and the CPU default.

Weights use spconv's layout, (C_out, k, k, k, C_in) indexed by the (x, y, z) kernel offset, so
a checkpoint moves between backends unchanged. Dense equivalents (checked in the tests):

* submanifold k3: ``F.conv3d(dense, W.permute(0, 4, 1, 2, 3), padding=1)`` at the active sites,
* k2/s2 down: ``F.conv3d(..., stride=2)`` at the parents ``floor(c / 2)``,
* k2 inverse: ``F.conv_transpose3d(..., W.permute(4, 0, 1, 2, 3), stride=2)`` at the children.

Two submanifold implementations, held together by the tests (forward, backward, gradcheck):

* ``impl="rulebook"`` (spconv's native algorithm; the default above ``AUTO_GATHER_BELOW``
  elements): per kernel offset the (in_row, out_row) pairs that exist; each tap gathers only its
  pairs, runs one GEMM with that tap's weight and adds into its output rows. The centre tap pairs
  every row with itself (one GEMM, no gather). A surface voxel has ~11 of its 27 neighbour sites
  (42 % on bench/head.py's sphere),
  so this skips ~60 % of the multiplies; autograd keeps only the gathered pairs for backward.
  Deterministic: within one tap every output row occurs at most once, so each ``index_add_`` adds
  at most one term per element, and the taps are added in a fixed order.
* ``impl="gather"`` (the reference): a (V, k^3) gather table (a zero row where a neighbour is
  absent), one gather and one GEMM per chunk of rows, absent taps multiplied as zeros.

The k2/s2 down conv uses a gather table of the 8 children and the inverse one GEMM to all 8
children, then a pick.
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator

import torch
from torch import Tensor

from .tensor import SparseTensor

__all__ = ["SUBM_IMPLS", "use_subm_impl", "subm_conv3d", "down_conv3d", "inverse_conv3d", "coord_keys"]

SUBM_IMPLS = ("rulebook", "gather")
SUBM_IMPL = "auto"  # what impl=None means; bench/head.py --compare switches it
# "auto": the gather table below this many V x C_in elements, where the rulebook's 26 small
# GEMMs and scatters cost more than the absent taps' zeros (bench/sparse.py: gather 2.5-3x
# faster at 858 voxels x 8 channels, about even at ~2k x 16, the rulebook faster from ~3.5k x 16)
AUTO_GATHER_BELOW = 1 << 15


@contextlib.contextmanager
def use_subm_impl(impl: str) -> Iterator[None]:
    """Run the enclosed block's submanifold convs (impl=None) with ``impl`` (benchmarks, tests)."""
    global SUBM_IMPL
    if impl not in SUBM_IMPLS + ("auto",):
        raise ValueError(f"unknown subm impl {impl!r}; choose one of {SUBM_IMPLS + ('auto',)}")
    old, SUBM_IMPL = SUBM_IMPL, impl
    try:
        yield
    finally:
        SUBM_IMPL = old


def coord_keys(coords: Tensor, lo: Tensor, ext: Tensor) -> Tensor:
    """Row-major int64 keys of (V, 4) coords inside the box [lo, lo + ext)."""
    c = coords - lo
    if float(ext.double().prod()) >= 2.0**62:
        raise ValueError("sparse grid too large for int64 keys")
    return ((c[:, 0] * ext[1] + c[:, 1]) * ext[2] + c[:, 2]) * ext[3] + c[:, 3]


_CHUNK_ELEMS = 1 << 24  # gathered (rows x taps x C_in) elements per matmul


def _neighbour_table(x: SparseTensor, k: int, cache: bool = True) -> Tensor:
    """(V, k^3) row of the neighbour at each kernel offset (x, y, z order), V where absent."""
    key = ("subm", x.stride, k)
    if key in x.cache:
        return x.cache[key]
    c = x.coords
    r = k // 2
    lo = c.min(0).values - torch.tensor([0, r, r, r], device=c.device)
    ext = c.max(0).values + torch.tensor([1, r + 1, r + 1, r + 1], device=c.device) - lo
    keys = coord_keys(c, lo, ext)
    skeys, perm = torch.sort(keys)
    cols = []
    e2, e3 = (int(v) for v in ext[2:].tolist())  # one host sync, not one per tap
    for dx, dy, dz in itertools.product(range(-r, r + 1), repeat=3):
        # the box is padded by r on every side, so a shifted key never wraps into another row
        q = keys + ((dx * e2 + dy) * e3 + dz)
        pos = torch.searchsorted(skeys, q).clamp_max(len(skeys) - 1)
        cols.append(torch.where(skeys[pos] == q, perm[pos], torch.full_like(pos, len(c))))
    table = torch.stack(cols, 1)
    if cache:
        x.cache[key] = table
    return table


def _gather_matmul(feats: Tensor, table: Tensor, w: Tensor) -> Tensor:
    """sum_t feats[table[:, t]] @ w[t] with row len(feats) meaning zero. w: (T, C_in, C_out)."""
    padded = torch.cat([feats, feats.new_zeros(1, feats.shape[1])])
    T, cin, cout = w.shape
    wf = w.reshape(T * cin, cout)
    step = max(1, _CHUNK_ELEMS // max(1, T * cin))
    parts = [padded[table[a:a + step]].reshape(-1, T * cin) @ wf for a in range(0, len(table), step)]
    return torch.cat(parts) if parts else feats.new_zeros(0, cout)


def _rulebook(x: SparseTensor, k: int) -> list[tuple[Tensor, Tensor]]:
    """Per kernel tap (x, y, z order): (in_rows, out_rows) of the neighbour pairs that exist,
    out_rows ascending; the centre tap is left empty (it is the identity pairing)."""
    key = ("subm_rulebook", x.stride, k)
    if key in x.cache:
        return x.cache[key]
    table = _neighbour_table(x, k, cache=False)
    centre = k**3 // 2
    empty = table.new_zeros(0)
    rules = []
    for t in range(k**3):
        if t == centre:
            rules.append((empty, empty))
            continue
        out_rows = torch.nonzero(table[:, t] < len(table)).squeeze(1)
        rules.append((table[out_rows, t], out_rows))
    x.cache[key] = rules
    return rules


def _rulebook_matmul(feats: Tensor, rules: list[tuple[Tensor, Tensor]], w: Tensor) -> Tensor:
    """out = feats @ w[centre] + sum_t scatter(out_rows_t, feats[in_rows_t] @ w[t]).
    w: (T, C_in, C_out); pairs are processed in chunks of ``_CHUNK_ELEMS`` gathered elements."""
    centre = w.shape[0] // 2
    out = feats @ w[centre]
    step = max(1, _CHUNK_ELEMS // max(1, feats.shape[1]))
    for t, (rows_in, rows_out) in enumerate(rules):
        for a in range(0, len(rows_out), step):
            # unique rows within a tap: one add per element, deterministic on CPU and CUDA
            out.index_add_(0, rows_out[a:a + step], feats.index_select(0, rows_in[a:a + step]) @ w[t])
    return out


def subm_conv3d(
    x: SparseTensor, weight: Tensor, bias: Tensor | None, impl: str | None = None
) -> SparseTensor:
    """Submanifold conv (output sites = input sites). weight: (C_out, k, k, k, C_in);
    impl: "rulebook" (only the neighbour pairs that exist), "gather" (the reference), "auto" (by
    size, see ``AUTO_GATHER_BELOW``) or None (``SUBM_IMPL``: "auto" unless :func:`use_subm_impl`
    says otherwise)."""
    impl = SUBM_IMPL if impl is None else impl
    if impl == "auto":
        impl = "gather" if x.feats.numel() < AUTO_GATHER_BELOW else "rulebook"
    k = weight.shape[1]
    w = weight.reshape(weight.shape[0], k**3, weight.shape[-1]).permute(1, 2, 0)  # (T, C_in, C_out)
    if impl == "rulebook":
        out = _rulebook_matmul(x.feats, _rulebook(x, k), w)
    elif impl == "gather":
        out = _gather_matmul(x.feats, _neighbour_table(x, k), w)
    else:
        raise ValueError(f"unknown subm impl {impl!r}; choose one of {SUBM_IMPLS + ('auto',)}")
    if bias is not None:
        out = out + bias
    return x.replace(out)


def _parent_map(x: SparseTensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Coarse coords (sorted), each fine voxel's parent row and child offset id (0..7), and the
    (V_coarse, 8) child table (V_fine where a child is absent)."""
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
    children = torch.full((len(uniq), 8), len(c), dtype=torch.long, device=c.device)
    children[inv, offset] = torch.arange(len(c), device=c.device)
    x.cache[key] = (coarse, inv, offset, children)
    return x.cache[key]


def down_conv3d(x: SparseTensor, weight: Tensor, bias: Tensor | None) -> SparseTensor:
    """k2/s2 conv onto the parent set unique(floor(c / 2)). weight: (C_out, 2, 2, 2, C_in)."""
    coarse, _, _, children = _parent_map(x)
    w = weight.reshape(weight.shape[0], 8, weight.shape[-1]).permute(1, 2, 0)
    out = _gather_matmul(x.feats, children, w)
    if bias is not None:
        out = out + bias
    return SparseTensor(out, coarse, x.stride * 2, x.backend, x.cache)


def inverse_conv3d(
    x: SparseTensor, weight: Tensor, bias: Tensor | None, target: SparseTensor
) -> SparseTensor:
    """Inverse of :func:`down_conv3d` onto exactly ``target``'s voxels (the set it came from).

    weight: (C_out, 2, 2, 2, C_in); out[c] = W[:, offset(c)] @ x[parent(c)].
    """
    coarse, inv, offset, _ = _parent_map(target)
    if len(coarse) != len(x):
        raise ValueError("inverse_conv3d: input is not the downsampled set of target")
    cout = weight.shape[0]
    w = weight.reshape(cout, 8, weight.shape[-1]).permute(2, 1, 0).reshape(weight.shape[-1], 8 * cout)
    out = (x.feats @ w).view(len(x), 8, cout)[inv, offset]  # all 8 children per parent, then pick
    if bias is not None:
        out = out + bias
    return target.replace(out)
