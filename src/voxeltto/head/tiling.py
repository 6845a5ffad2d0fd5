"""Spatially tiled sparse U-Net and decoder for fused grids larger than a memory budget.

Tiles. The active voxels (coords (V, 4) ``[batch, x, y, z]``, level-0 grid indices) are split
into cubes of S = ``tile_size`` voxels per side, tile t = floor(c / S) per axis, in the
**absolute** grid (tile origins are multiples of S; coordinates are never shifted, so the U-Net's
coarse grids floor(c / 2^l) are the same in every tile as in the whole grid). Each tile runs on
its own voxels plus every active voxel within ``halo`` voxels of its cube (per axis: the box
[tS - h, tS + S - 1 + h]); only its own voxels' outputs are kept and put back in the input order.
The result equals the untiled run when ``halo`` covers the receptive field, up to float rounding
of GEMMs over different row counts (the tests: <= 1e-12 in float64, <= 1e-5 in float32).

Receptive field of :class:`SparseUNet` (L levels; r_e[l], r_d[l]: the summed kernel radii k // 2
of the submanifold convs of encoder / decoder level l; DownConv k2/s2 maps level-l node q to
parent floor(q / 2), UpConv is its inverse; the stem, LayerNorm, GELU are per voxel). Per axis,
follow the output voxel c back to the rightmost input it depends on (the deepest path dominates:
going up and back down the encoder covers a whole coarse cell, a skip only its own node):

    u_0 = c + r_d[0],   u_l = floor(u_(l-1) / 2) + r_d[l]        (decoder, levels 0 .. L-2)
    v_(L-1) = floor(u_(L-2) / 2) + r_e[L-1]                     (bottom; c + r_e[0] when L = 1)
    v_l = 2 v_(l+1) + 1 + r_e[l]                                (encoder back down, l = L-2 .. 0)
    right(c) = v_0 - c;   left(c) likewise with -r, floor and 2 v_(l+1) (no + 1), = c - v_0.

The floors make the reach depend on c mod 2^(L-1) and nothing else (shifting c by the coarsest
stride shifts every node by a whole cell), so it is periodic: :func:`unet_reach` evaluates it,
and the tests check it voxel by voxel against perturbations of a dense grid. The halo a tile
needs is the largest reach out of its cube: for tiles aligned to the coarsest stride (S a
multiple of 2^(L-1), so tile origins are too) only the first and last coarse cell of the cube
count, halo = max(max_m -leftmost(m), max_m rightmost(m) - (2^(L-1) - 1)) over m < 2^(L-1);
unaligned tiles need the full max_m max(left(m), right(m)) (:func:`unet_halo`). Aligned
(unaligned) halos: one block per level, 2 for L = 1, 8 (9) for L = 2 (preset tiny), 22 (23) for
L = 3 (da3-small, da3-base), 46 (51) for L = 4; two blocks, 16 (17) for L = 2 and 92 (95) for
L = 4 (da3-large, da3-giant). A halo of one voxel less changes outputs (tested).

Global operations break tiling: the U-Net and decoder here have none (LayerNorm normalises each
voxel over its channels; no BatchNorm, no pooling over voxels, no attention), so tiling is exact.
:func:`run_tiled` refuses modules holding a BatchNorm in training mode (its statistics are taken
over all voxels of the call); in eval mode BatchNorm is a per-voxel affine map and is fine. The
decoder is per voxel (receptive field 0): :func:`decode_chunked` just splits its rows.

Note that ``SparseResBlock`` zero-initialises its second conv: an untrained U-Net's effective
receptive field is smaller. The halo above is what trained weights need.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from voxeltto.core.gaussians import Gaussians

from .decoder import DecodedGaussians, SelfSplittingDecoder
from .head import VoxelHead, voxel_inputs
from .sparse import DownConv3d, SparseTensor, SubMConv3d, UpConv3d
from .unet import SparseUNet
from .voxelize import Voxels

__all__ = [
    "Tile", "decode_chunked", "iter_tiles", "plan_tile_size", "refine_decode_tiled", "refine_tiled",
    "run_tiled", "run_unet_tiled", "tile_voxel_counts", "unet_alignment", "unet_halo", "unet_reach",
]


# --------------------------------------------------------------------------------------------
# receptive field of the U-Net
# --------------------------------------------------------------------------------------------
def _subm_radius(blocks: nn.Module) -> int:
    return sum(m.kernel_size // 2 for m in blocks.modules() if isinstance(m, SubMConv3d))


def _check_unet(unet: SparseUNet) -> None:
    for m in unet.modules():
        if isinstance(m, (DownConv3d, UpConv3d)) and m.kernel_size != 2:
            raise ValueError(f"the U-Net reach assumes k2/s2 down/up convs, found {m!r}")
        if isinstance(m, nn.Conv3d):  # a dense conv would not be accounted for
            raise ValueError(f"the U-Net reach does not know the receptive field of {m!r}")


def unet_alignment(unet: SparseUNet) -> int:
    """The coarsest stride 2^(L-1) of an L-level U-Net: tile sizes that are multiples of it are aligned."""
    return 1 << (unet.levels - 1)


def _radii(unet: SparseUNet) -> tuple[list[int], list[int]]:
    """Summed submanifold kernel radii per encoder and decoder level (see the module doc)."""
    _check_unet(unet)
    return [_subm_radius(b) for b in unet.enc], [_subm_radius(b) for b in unet.dec]


def _extreme_input(unet: SparseUNet, c: Tensor, sign: int) -> Tensor:
    """The right- (sign +1) or leftmost (sign -1) level-0 input coordinate output c depends on."""
    r_e, r_d = _radii(unet)
    L = unet.levels
    if L == 1:
        return c + sign * r_e[0]
    u = c + sign * r_d[0]
    for lvl in range(1, L - 1):
        u = torch.div(u, 2, rounding_mode="floor") + sign * r_d[lvl]
    v = torch.div(u, 2, rounding_mode="floor") + sign * r_e[L - 1]
    for lvl in range(L - 2, -1, -1):
        v = 2 * v + (1 if sign > 0 else 0) + sign * r_e[lvl]
    return v


def unet_reach(unet: SparseUNet, c: Tensor) -> tuple[Tensor, Tensor]:
    """Per level-0 coordinate c (int64, any shape): how far the output at c reaches into the input
    per axis, (left(c), right(c)): it depends on the inputs in [c - left(c), c + right(c)]."""
    return c - _extreme_input(unet, c, -1), _extreme_input(unet, c, 1) - c


def unet_halo(unet: SparseUNet, tile_size: int | None = None) -> int:
    """Halo (voxels per side) that makes a tiled run exact (see the module doc): for tiles aligned
    to the coarsest stride (``tile_size`` a multiple of :func:`unet_alignment`, or None) the
    reach out of a tile's first and last coarse cell, otherwise the largest reach of any voxel."""
    al = unet_alignment(unet)
    m = torch.arange(al)
    if tile_size is None or tile_size % al == 0:
        return int(max((-_extreme_input(unet, m, -1)).max(), (_extreme_input(unet, m, 1) - (al - 1)).max()))
    left, right = unet_reach(unet, m)
    return int(torch.maximum(left, right).max())


# --------------------------------------------------------------------------------------------
# tiles
# --------------------------------------------------------------------------------------------
@dataclass
class Tile:
    """One tile: index (4,) ``[batch, tx, ty, tz]``; own: (n,) rows of the input it owns;
    members: (m,) ascending rows it runs on (own plus halo); own_pos: (n,) own's positions in members."""

    index: Tensor
    own: Tensor
    members: Tensor
    own_pos: Tensor


def _tile_of(coords: Tensor, tile_size: int) -> Tensor:
    return torch.cat([coords[:, :1], torch.div(coords[:, 1:], tile_size, rounding_mode="floor")], 1)


def _check_tiling(coords: Tensor, tile_size: int, halo: int) -> Tensor:
    """Validated (V, 4) coords; (V, 3) ones (one scene) get batch 0."""
    if coords.dim() == 2 and coords.shape[1] == 3:
        coords = torch.cat([torch.zeros_like(coords[:, :1]), coords], 1)
    if coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"coords must be (V, 4) [batch, x, y, z] or (V, 3), got {tuple(coords.shape)}")
    if int(tile_size) != tile_size or tile_size < 1:
        raise ValueError(f"tile_size must be a positive integer, got {tile_size}")
    if int(halo) != halo or halo < 0:
        raise ValueError(f"halo must be a non-negative integer, got {halo}")
    return coords.long()


def iter_tiles(coords: Tensor, tile_size: int, halo: int) -> Iterator[Tile]:
    """The non-empty tiles of (V, 4) (or (V, 3)) coords, in lexicographic tile order (module doc).

    Each tile's members are found among the voxels of the (2n + 1)^3 tiles around it,
    n = ceil(halo / tile_size), then filtered to the halo box: O(V (2n + 1)^3) in all.
    """
    coords = _check_tiling(coords, tile_size, halo)
    if len(coords) == 0:
        return
    S, h = int(tile_size), int(halo)
    t = _tile_of(coords, S)
    tiles, inv, counts = torch.unique(t, dim=0, return_inverse=True, return_counts=True)
    order = torch.argsort(inv, stable=True)  # rows grouped by tile, ascending within a tile
    starts = torch.cumsum(counts, 0) - counts
    n = -(-h // S)
    lo = tiles.min(0).values - torch.tensor([0, n, n, n], device=t.device)
    ext = tiles.max(0).values + torch.tensor([1, n + 1, n + 1, n + 1], device=t.device) - lo

    def key(x: Tensor) -> Tensor:
        c = x - lo
        return ((c[..., 0] * ext[1] + c[..., 1]) * ext[2] + c[..., 2]) * ext[3] + c[..., 3]

    tkeys = key(tiles)  # ascending: unique sorts lexicographically, the box keys are row-major
    r = torch.arange(-n, n + 1, device=t.device)
    offs = torch.cartesian_prod(r, r, r)
    offs = torch.cat([torch.zeros_like(offs[:, :1]), offs], 1)  # (K, 4), batch offset 0
    nkeys = key(tiles[:, None, :] + offs[None])  # (T, K)
    pos = torch.searchsorted(tkeys, nkeys).clamp_max(len(tkeys) - 1)
    found = tkeys[pos] == nkeys
    cell = coords[:, 1:]
    st, ct = starts.tolist(), counts.tolist()
    for j in range(len(tiles)):
        own = order[st[j]:st[j] + ct[j]]
        nb = pos[j][found[j]].tolist()
        cand = torch.cat([order[st[i]:st[i] + ct[i]] for i in nb])
        box_lo = tiles[j, 1:] * S - h
        box_hi = tiles[j, 1:] * S + (S - 1 + h)
        cc = cell[cand]
        members = torch.sort(cand[((cc >= box_lo) & (cc <= box_hi)).all(1)]).values
        yield Tile(tiles[j], own, members, torch.searchsorted(members, own))


def tile_voxel_counts(coords: Tensor, tile_size: int, halo: int, *,
                      chunk: int = 1 << 18) -> tuple[Tensor, Tensor]:
    """Voxels each tile runs on (own plus halo), without building the tiles. coords: (V, 4) or (V, 3).

    A voxel at c lies in the halo box of tile t (per axis) iff floor((c - h) / S) <= t <=
    floor((c + h) / S); the (voxel, tile) pairs are counted ``chunk`` voxels at a time.
    Returns the tile indices (T, 4) (every tile touched, also those owning no voxel) and counts (T,).
    """
    coords = _check_tiling(coords, tile_size, halo)
    S, h = int(tile_size), int(halo)
    if len(coords) == 0:
        return coords.new_zeros(0, 4), coords.new_zeros(0)
    dev = coords.device
    lo_all = torch.cat([coords[:, :1].min(0).values,
                        torch.div(coords[:, 1:].min(0).values - h, S, rounding_mode="floor")])
    hi_all = torch.cat([coords[:, :1].max(0).values,
                        torch.div(coords[:, 1:].max(0).values + h, S, rounding_mode="floor")])
    ext = hi_all - lo_all + 1
    if float(ext.double().prod()) >= 2.0**62:
        raise ValueError("tile grid too large for int64 keys")
    counts = torch.zeros(0, dtype=torch.long, device=dev)
    keys = torch.zeros(0, dtype=torch.long, device=dev)
    for a in range(0, len(coords), chunk):
        c = coords[a:a + chunk]
        lo = torch.div(c[:, 1:] - h, S, rounding_mode="floor")
        hi = torch.div(c[:, 1:] + h, S, rounding_mode="floor")
        r = torch.arange(int((hi - lo).max()) + 1, device=dev)
        offs = torch.cartesian_prod(r, r, r)  # (K, 3)
        tl = lo[:, None, :] + offs[None]  # (n, K, 3) candidate tiles per voxel
        ok = (tl <= hi[:, None, :]).all(-1)
        t = torch.cat([c[:, None, :1].expand(-1, offs.shape[0], 1), tl], -1)[ok] - lo_all
        k = ((t[:, 0] * ext[1] + t[:, 1]) * ext[2] + t[:, 2]) * ext[3] + t[:, 3]
        u, n = torch.unique(k, return_counts=True)
        keys, inv = torch.unique(torch.cat([keys, u]), return_inverse=True)
        counts = torch.zeros(len(keys), dtype=torch.long, device=dev).index_add_(
            0, inv, torch.cat([counts, n]))
    # decode the row-major keys back to tile indices
    t3 = keys % ext[3]
    t2 = (keys // ext[3]) % ext[2]
    t1 = (keys // (ext[3] * ext[2])) % ext[1]
    t0 = keys // (ext[3] * ext[2] * ext[1])
    return torch.stack([t0, t1, t2, t3], 1) + lo_all, counts


def plan_tile_size(coords: Tensor, max_voxels: int, *, halo: int, align: int = 1) -> int | None:
    """The tile size for a voxel budget: None when all V voxels fit in one run (V <= max_voxels),
    else the largest S found, a multiple of ``align`` and at least ``halo``, for which every tile
    plus its halo holds at most ``max_voxels`` voxels (:func:`tile_voxel_counts`; a binary search
    over S, every returned S checked; counted 32 k voxels at a time: with the default chunk, the
    candidate arrays of a 0.8 M-voxel grid took ~1 GB, more than the tiled run itself). Memory of
    a sparse U-Net run grows with its voxel count,
    so the budget bounds the peak of each tile's run. Raises ``ValueError`` when even the smallest
    such tile exceeds the budget (then the halo alone holds too many voxels: raise the budget).
    """
    if max_voxels < 1:
        raise ValueError(f"max_voxels must be positive, got {max_voxels}")
    if align < 1:
        raise ValueError(f"align must be positive, got {align}")
    if len(coords) <= max_voxels:
        return None
    coords = _check_tiling(coords, 1, halo)
    ext = int((coords[:, 1:].max(0).values - coords[:, 1:].min(0).values).max()) + 1
    m_lo = max(1, -(-halo // align))
    m_hi = max(m_lo, -(-ext // align))

    def peak(m: int) -> int:  # 32 k voxels a chunk: its (voxel, tile) candidates stay ~100 MB
        return int(tile_voxel_counts(coords, m * align, halo, chunk=1 << 15)[1].max())

    if peak(m_lo) > max_voxels:
        raise ValueError(
            f"voxel budget {max_voxels} too small: tiles of {m_lo * align} voxels with a halo of {halo} "
            f"hold up to {peak(m_lo)} voxels; raise the budget"
        )
    best = m_lo
    lo, hi = m_lo + 1, m_hi
    while lo <= hi:
        mid = (lo + hi) // 2
        if peak(mid) <= max_voxels:
            best, lo = mid, mid + 1
        else:
            hi = mid - 1
    return best * align


# --------------------------------------------------------------------------------------------
# tiled runs
# --------------------------------------------------------------------------------------------
def _check_no_global_ops(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training:
            raise ValueError(
                f"{type(m).__name__} in training mode normalises over all voxels of a call, so a tiled "
                "run differs from the untiled one; call module.eval() or run it untiled"
            )


def run_tiled(module: nn.Module, x: SparseTensor, tile_size: int, halo: int, *,
              levels: int = 8) -> SparseTensor:
    """``module(x)`` computed tile by tile: module maps a SparseTensor to one on the same voxels
    (rows in input order), e.g. :class:`SparseUNet`. x: (V, C) feats, (V, 4) coords, stride 1.

    Each tile runs on its members as a fresh tensor (same backend; ``levels`` as in
    :meth:`SparseTensor.from_coords`) and keeps its own rows; the output (V, C') is in x's row
    order. One tile (the whole grid fits) runs ``module(x)`` itself, so the result is identical.
    Exact when ``halo`` covers the module's receptive field (:func:`unet_halo` for the U-Net).
    """
    if x.stride != 1:
        raise ValueError(f"run_tiled expects a level-0 tensor (stride 1), got stride {x.stride}")
    _check_no_global_ops(module)
    tiles = iter_tiles(x.coords, tile_size, halo)
    first = next(tiles, None)
    second = next(tiles, None)
    if second is None:
        return module(x)
    rows, outs = [], []
    for tile in (first, second, *tiles):
        sub = SparseTensor.from_coords(x.feats[tile.members], x.coords[tile.members], backend=x.backend,
                                       levels=levels)
        y = module(sub)
        if y.feats.shape[0] != len(tile.members):
            raise ValueError("run_tiled needs a module whose output rows are its input voxels")
        outs.append(y.feats[tile.own_pos])
        rows.append(tile.own)
        del sub, y
    inv = torch.empty(len(x), dtype=torch.long, device=x.coords.device)
    inv[torch.cat(rows)] = torch.arange(len(x), device=x.coords.device)
    return x.replace(torch.cat(outs)[inv])


def run_unet_tiled(unet: SparseUNet, x: SparseTensor, tile_size: int | None, *, halo: int | None = None,
                   levels: int = 8) -> SparseTensor:
    """:func:`run_tiled` with the U-Net's own halo (:func:`unet_halo`); ``tile_size`` None: untiled."""
    if tile_size is None:
        return unet(x)
    return run_tiled(unet, x, tile_size, unet_halo(unet, tile_size) if halo is None else halo, levels=levels)


def refine_tiled(head: VoxelHead, voxels: Voxels, *, max_voxels: int | None = None,
                 tile_size: int | None = None) -> Tensor:
    """:meth:`VoxelHead.refine` under a voxel budget: (V, channels[0]), rows in the voxels' order.

    ``tile_size`` given: those tiles; else :func:`plan_tile_size` for ``max_voxels`` (None: untiled)
    with an aligned tile size and the U-Net's halo. Identical to ``head.refine`` when one tile holds
    the grid.
    """
    levels = max(8, head.unet.levels)
    x = SparseTensor.from_coords(voxel_inputs(voxels), voxels.coords, backend=head.cfg.unet.backend,
                                 levels=levels)
    tile_size = _plan(head, x.coords, max_voxels, tile_size)
    return run_unet_tiled(head.unet, x, tile_size, levels=levels).feats


def _plan(head: VoxelHead, coords: Tensor, max_voxels: int | None, tile_size: int | None) -> int | None:
    if tile_size is None and max_voxels is not None:
        al = unet_alignment(head.unet)
        tile_size = plan_tile_size(coords, max_voxels, halo=unet_halo(head.unet), align=al)
    return tile_size


def refine_decode_tiled(head: VoxelHead, voxels: Voxels, *, max_voxels: int | None = None,
                        tile_size: int | None = None) -> DecodedGaussians:
    """``head.decode(head.refine(voxels), voxels)`` under a voxel budget, tile by tile: each tile's
    own voxels are decoded as soon as its U-Net run ends, so what the whole grid holds at once is
    its decoded Gaussians (n per voxel, written into place), never its (V, C) U-Net features nor
    a whole-grid U-Net run. The same Gaussians in the same voxel-major order (rows v n .. v n + n - 1
    of voxel v) as the untiled call, up to the float rounding of :func:`run_tiled`; one tile (or no
    budget) is the untiled call itself. Tiles as :func:`refine_tiled`."""
    levels = max(8, head.unet.levels)
    tile_size = _plan(head, voxels.coords, max_voxels, tile_size)
    if tile_size is None:
        return head.decode(head.refine(voxels), voxels)
    _check_no_global_ops(head.unet)
    halo = unet_halo(head.unet, tile_size)
    tiles = list(iter_tiles(voxels.coords, tile_size, halo))
    if len(tiles) == 1:
        return head.decode(head.refine(voxels), voxels)
    inputs = voxel_inputs(voxels)
    V, n = len(voxels), head.decoder.cfg.gaussians_per_voxel
    fields = ("means", "quats", "scales", "opacities", "sh")
    out: dict[str, Tensor] = {}
    voxel = torch.empty(V * n, dtype=torch.long, device=inputs.device)
    child = torch.empty(V * n, dtype=torch.long, device=inputs.device)
    for tile in tiles:
        sub = SparseTensor.from_coords(inputs[tile.members], voxels.coords[tile.members],
                                       backend=head.cfg.unet.backend, levels=levels)
        feats = head.unet(sub).feats[tile.own_pos]
        del sub
        own = tile.own
        fp = None if voxels.footprint is None else voxels.footprint[own]
        d = head.decoder(feats, voxels.centers[own], voxels.colors[own], voxels.voxel_size, fp)
        del feats
        rows = (own[d.voxel] * n + d.child)  # where each decoded row goes in the untiled order
        for f in fields:
            t = getattr(d.gaussians, f)
            if f not in out:
                out[f] = torch.empty((V * n, *t.shape[1:]), dtype=t.dtype, device=t.device)
            out[f].index_copy_(0, rows, t)
        voxel.index_copy_(0, rows, own[d.voxel])
        child.index_copy_(0, rows, d.child)
        del d
    return DecodedGaussians(Gaussians(**out), voxel, child)


def decode_chunked(decoder: SelfSplittingDecoder, feats: Tensor, voxels: Voxels,
                   max_voxels: int | None = None) -> DecodedGaussians:
    """The per-voxel decoder on ``max_voxels`` rows at a time; the same voxel-major Gaussians
    (rows v n .. v n + n - 1 of voxel v) as one call. feats: (V, C) U-Net output."""
    V = feats.shape[0]
    if max_voxels is None or V <= max_voxels:
        return decoder(feats, voxels.centers, voxels.colors, voxels.voxel_size, voxels.footprint)
    if max_voxels < 1:
        raise ValueError(f"max_voxels must be positive, got {max_voxels}")
    parts = [(a, decoder(feats[a:a + max_voxels], voxels.centers[a:a + max_voxels],
                         voxels.colors[a:a + max_voxels], voxels.voxel_size,
                         None if voxels.footprint is None else voxels.footprint[a:a + max_voxels]))
             for a in range(0, V, max_voxels)]
    return DecodedGaussians(
        Gaussians.cat([p.gaussians for _, p in parts]),
        torch.cat([p.voxel + a for a, p in parts]),
        torch.cat([p.child for _, p in parts]),
    )
