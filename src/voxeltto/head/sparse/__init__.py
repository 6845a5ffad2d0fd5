"""A small sparse 3D convolution interface with two backends sharing one weight layout.

* ``torch``: pure PyTorch (sort + searchsorted rulebooks, gather / matmul / index_add); the
  reference and the default on CPU.
* ``spconv``: the field's library (default on CUDA when installed).

Layers (:mod:`.modules`) hold weights as (C_out, k, k, k, C_in) and dispatch on
``SparseTensor.backend``, so ``SparseTensor.from_coords(feats, coords, backend=...)`` is the only
place a backend is chosen.
"""

from . import spconv_backend  # noqa: F401  (registers the spconv mirror of SparseTensor.from_coords)
from .modules import DownConv3d, SparseGELU, SparseLayerNorm, SparseLinear, SubMConv3d, UpConv3d
from .tensor import BACKENDS, SparseTensor, resolve_backend

__all__ = ["BACKENDS", "DownConv3d", "SparseGELU", "SparseLayerNorm", "SparseLinear", "SparseTensor",
           "SubMConv3d", "UpConv3d", "resolve_backend"]
