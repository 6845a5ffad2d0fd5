"""spconv backend (default on CUDA): the same three ops as :mod:`.torch_backend`, same weights.

spconv's regular stride-2 k3 conv dilates the active set, so downsampling uses k2/s2 with an
``indice_key`` and its ``SparseInverseConv3d``, which restores exactly the input set
(``tests/test_sparse.py`` holds it to the torch backend, forward and backward). On machines
without an NVIDIA driver spconv's backward calls
``torch.cuda.current_stream()`` before looking at the device; :func:`_patch_cpu_stream` makes that
lookup return stream 0 (the verified workaround), and only ``ConvAlgo.Native`` runs on CPU.

spconv's CPU kernels race when torch runs more than one intra-op thread: on a 2-core machine
5-20 of 80 repeated k2/s2 + SubM passes gave wrong rows at 2 threads, 0 of 80 at 1 thread. CPU
calls therefore run single-threaded here; run a CPU *backward* through spconv inside
:func:`single_thread` as well (autograd calls the kernels outside this module).
"""

from __future__ import annotations

import contextlib

import torch
from torch import Tensor

from .tensor import SparseTensor, register_mirror

__all__ = ["available", "single_thread", "to_spconv", "subm_conv3d", "down_conv3d", "inverse_conv3d"]

_PATCHED = False


def available() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        return False
    return True


def _sp():
    global _PATCHED
    try:
        import spconv.pytorch as spconv
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ValueError("sparse backend 'spconv' requested but spconv is not installed") from e
    if not _PATCHED and not torch.cuda.is_available():
        _patch_cpu_stream()
        _PATCHED = True
    return spconv


@contextlib.contextmanager
def single_thread():
    """Run the enclosed torch work with one intra-op thread (see the module note)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _patch_cpu_stream() -> None:
    from spconv.pytorch import cppcore, ops

    def _stream() -> int:
        return torch.cuda.current_stream().cuda_stream if torch.cuda.is_available() else 0

    ops.get_current_stream = _stream
    cppcore.get_current_stream = _stream


@register_mirror("spconv")
def to_spconv(feats: Tensor, coords: Tensor, levels: int = 8):
    """(V, C) features and (V, 4) int64 [batch, x, y, z] -> spconv.SparseConvTensor.

    The grid is shifted by a multiple of 2^levels so that floor(c / 2^l) parents are unchanged.
    """
    spconv = _sp()
    align = 1 << levels
    origin = torch.div(coords[:, 1:].min(0).values, align, rounding_mode="floor") * align
    idx = coords.clone()
    idx[:, 1:] -= origin
    # a k2/s2 conv drops a last odd row, so the extent is padded to a multiple of 2^levels too
    shape = ((torch.div(idx[:, 1:].max(0).values, align, rounding_mode="floor") + 1) * align).tolist()
    batch = int(coords[:, 0].max()) + 1
    t = spconv.SparseConvTensor(feats, idx.int().contiguous(), shape, batch)
    t._voxeltto_origin = origin
    return t


def _algo(spconv, device: torch.device):
    return spconv.ConvAlgo.Native if device.type != "cuda" else None


def _make(kind: str, weight: Tensor, key: str, has_bias: bool):
    """A fresh spconv module for one call (reusing modules across calls gave wrong results on
    CPU); built on the meta device so nothing is allocated, then the caller's weights go in."""
    spconv = _sp()
    cout, k, cin = weight.shape[0], weight.shape[1], weight.shape[-1]
    kw = dict(bias=has_bias, indice_key=key)
    algo = _algo(spconv, weight.device)
    if algo is not None:
        kw["algo"] = algo
    with torch.device("meta"):
        if kind == "subm":
            return spconv.SubMConv3d(cin, cout, k, **kw)
        if kind == "down":
            return spconv.SparseConv3d(cin, cout, 2, stride=2, **kw)
        return spconv.SparseInverseConv3d(cin, cout, 2, **kw)


def _run(kind: str, sp_in, weight: Tensor, bias: Tensor | None, key: str):
    mod = _make(kind, weight, key, bias is not None)
    # the caller's tensors themselves, so gradients reach its Parameters and nothing is copied
    mod._parameters["weight"] = weight
    mod._parameters["bias"] = bias
    if weight.device.type == "cuda":
        return mod(sp_in)
    with single_thread():
        return mod(sp_in)


def _coords_of(sp, stride: int) -> Tensor:
    idx = sp.indices.long()
    out = idx.clone()
    out[:, 1:] += torch.div(sp._voxeltto_origin, stride, rounding_mode="floor")
    return out


def subm_conv3d(x: SparseTensor, weight: Tensor, bias: Tensor | None) -> SparseTensor:
    y = _run("subm", x.sp, weight, bias, f"subm{x.stride}")
    y._voxeltto_origin = x.sp._voxeltto_origin
    return SparseTensor(y.features, x.coords, x.stride, x.backend, x.cache, y)


def down_conv3d(x: SparseTensor, weight: Tensor, bias: Tensor | None) -> SparseTensor:
    y = _run("down", x.sp, weight, bias, f"down{x.stride}")
    y._voxeltto_origin = x.sp._voxeltto_origin
    return SparseTensor(y.features, _coords_of(y, x.stride * 2), x.stride * 2, x.backend, x.cache, y)


def inverse_conv3d(
    x: SparseTensor, weight: Tensor, bias: Tensor | None, target: SparseTensor
) -> SparseTensor:
    y = _run("inverse", x.sp, weight, bias, f"down{target.stride}")
    if y.indices.shape[0] != len(target):
        raise ValueError("inverse_conv3d: input is not the downsampled set of target")
    y._voxeltto_origin = target.sp._voxeltto_origin
    return SparseTensor(y.features, target.coords, target.stride, target.backend, target.cache, y)
