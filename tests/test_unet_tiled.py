"""Tiled sparse U-Net (issue 19): reach formula vs perturbations, tiled == untiled, halo too small fails.

Every parameter is randomised (the res blocks' second conv starts at zero, which would hide most
of the receptive field). Tolerances (max abs difference, outputs ~1): float64 <= 1e-12; float32
<= 3e-5 and no further from the float64 result than the untiled float32 run (which is itself
~1e-5 off it: only the summation order differs, GEMM blocking and the subm impl change with the
row count).
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from voxeltto.head.config import HeadConfig, UNetConfig
from voxeltto.head.head import VoxelHead
from voxeltto.head.lift import PointCloud
from voxeltto.head.sparse import SparseTensor, spconv_backend
from voxeltto.head.tiling import (
    decode_chunked,
    iter_tiles,
    plan_tile_size,
    refine_decode_tiled,
    refine_tiled,
    run_tiled,
    run_unet_tiled,
    tile_voxel_counts,
    unet_alignment,
    unet_halo,
    unet_reach,
)
from voxeltto.head.unet import SparseUNet
from voxeltto.head.voxelize import voxelize

torch.set_num_threads(1)


def _randomize(m: nn.Module, seed: int = 0) -> nn.Module:
    """He-scaled weights and near-1 norms at every layer (also the zero-initialised ones), so that
    long paths through the net stay far above float64 rounding."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in m.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=g, dtype=p.dtype))
            elif p.dim() > 1:
                p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * (2.0 / p[0].numel()) ** 0.5)
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return m


def _unet(channels, blocks=1, in_dim=3, dtype=torch.float64):
    cfg = UNetConfig(channels=channels, blocks=blocks, backend="torch")
    return _randomize(SparseUNet(in_dim, cfg)).to(dtype)


def _grid(shape=(72, 20, 20), density=0.3, in_dim=3, seed=0, dtype=torch.float64, origin=(-37, 5, -11)):
    g = torch.Generator().manual_seed(seed)
    axes = [torch.arange(n) for n in shape]
    c = torch.cartesian_prod(*axes)
    c = c[torch.rand(len(c), generator=g) < density] + torch.tensor(origin)
    c = c[torch.randperm(len(c), generator=g)]  # rows in no spatial order
    f = torch.randn(len(c), in_dim, generator=g, dtype=torch.float64).to(dtype)
    return SparseTensor.from_coords(f, c, backend="torch")


@pytest.mark.parametrize("channels,blocks", [([4], 1), ([4, 6], 1), ([4, 6, 8], 1), ([4, 6], 2)])
def test_reach_formula_matches_perturbations(channels, blocks):
    """Perturb one input voxel of a dense grid: exactly the outputs the formula names change."""
    u = _unet(channels, blocks)
    R = unet_halo(u, tile_size=1)
    X = 2 * R + 12
    xs = torch.arange(X)
    coords = torch.cartesian_prod(xs, torch.arange(2), torch.arange(2))
    f = torch.randn(len(coords), 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    y0 = u(SparseTensor.from_coords(f, coords, backend="torch")).feats
    left, right = unet_reach(u, xs)
    al = unet_alignment(u)
    for x0 in range(R + 2, R + 2 + 2 * al):  # every residue modulo the coarsest stride
        f2 = f.clone()
        f2[(coords == torch.tensor([x0, 0, 0])).all(1)] += torch.randn(3, dtype=torch.float64)
        y1 = u(SparseTensor.from_coords(f2, coords, backend="torch")).feats
        changed = torch.zeros(X, dtype=torch.bool)
        changed[coords[(y1 - y0).abs().amax(1) > 1e-14, 0]] = True
        predicted = (xs - left <= x0) & (x0 <= xs + right)
        assert torch.equal(changed, predicted), (x0, torch.nonzero(changed ^ predicted).flatten().tolist())
    assert int(torch.maximum(left, right).max()) == R
    # the closed forms quoted in the module doc
    L = len(channels)
    expected = {(1, 1): (2, 2), (2, 1): (8, 9), (3, 1): (22, 23), (2, 2): (16, 17)}[(L, blocks)]
    assert (unet_halo(u), R) == expected


@pytest.mark.parametrize("channels,tile", [([4, 6], 16), ([4, 6, 8], 12)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_tiled_equals_untiled(channels, tile, dtype):
    u = _unet(channels, dtype=dtype)
    x = _grid(dtype=dtype)
    assert tile % unet_alignment(u) == 0
    tiles = list(iter_tiles(x.coords, tile, unet_halo(u)))
    assert len(tiles) >= 8 and max(len(t.members) for t in tiles) < len(x)  # several real tiles
    with torch.no_grad():
        ref = u(x).feats
        got = run_unet_tiled(u, x, tile).feats
        truth = _unet(channels)(_grid()).feats  # the same net and grid in float64
    assert got.shape == ref.shape and got.dtype == dtype
    diff = float((got - ref).abs().max())
    if dtype == torch.float64:
        assert diff <= 1e-12
    else:
        # float32: the untiled run is itself ~1e-5 off the float64 result on these random nets
        # (outputs ~1; the subm impl and GEMM blocking change with the row count); the tiled run
        # is no further from float64 than that
        err_untiled = float((ref.double() - truth).abs().max())
        assert diff <= 3e-5 and err_untiled <= 3e-5
        assert float((got.double() - truth).abs().max()) <= 1.5 * err_untiled


def test_one_tile_is_identical_and_tiles_partition():
    u = _unet([4, 6])
    x = _grid(shape=(20, 12, 9))
    with torch.no_grad():
        assert torch.equal(run_unet_tiled(u, x, 64).feats, u(x).feats)
        assert torch.equal(run_unet_tiled(u, x, None).feats, u(x).feats)
    tiles = list(iter_tiles(x.coords, 8, 3))
    own = torch.sort(torch.cat([t.own for t in tiles])).values
    assert torch.equal(own, torch.arange(len(x)))  # every voxel owned exactly once
    for t in tiles:
        assert torch.equal(t.members[t.own_pos], t.own)
        c = x.coords[t.members, 1:]
        lo, hi = t.index[1:] * 8 - 3, t.index[1:] * 8 + 10
        assert bool(((c >= lo) & (c <= hi)).all())
        # members are all voxels in the box: compare with a brute-force mask
        box = ((x.coords[:, 1:] >= lo) & (x.coords[:, 1:] <= hi)).all(1)
        assert torch.equal(torch.nonzero(box).flatten(), t.members)


@pytest.mark.parametrize("channels", [[4, 6], [4, 6, 8]])
def test_halo_one_voxel_too_small_changes_outputs(channels):
    u = _unet(channels)
    x = _grid(shape=(64, 16, 16), density=0.5)
    al = unet_alignment(u)
    with torch.no_grad():
        ref = u(x).feats
        for tile in (4 * al, 4 * al + 1):  # aligned and unaligned tiles
            h = unet_halo(u, tile)
            exact = run_tiled(u, x, tile, h).feats
            short = run_tiled(u, x, tile, h - 1).feats
            assert float((exact - ref).abs().max()) <= 1e-12, tile
            assert float((short - ref).abs().max()) > 1e-6, tile
    assert unet_halo(u, 4 * al + 1) > unet_halo(u, 4 * al)  # alignment saves halo


def test_tile_voxel_counts_and_budget():
    x = _grid(shape=(120, 30, 8), density=0.4, seed=3)
    S, h = 12, 5
    tiles, counts = tile_voxel_counts(x.coords, S, h, chunk=777)  # chunked counting
    brute = {tuple(t.index.tolist()): len(t.members) for t in iter_tiles(x.coords, S, h)}
    got = {tuple(t.tolist()): int(n) for t, n in zip(tiles, counts)}
    assert all(got[k] == v for k, v in brute.items())
    # tiles that own no voxel but hold some in their halo are counted too (they never run)
    assert set(brute) <= set(got)
    u = _unet([4, 6])
    halo, al = unet_halo(u), unet_alignment(u)
    assert plan_tile_size(x.coords, len(x), halo=halo, align=al) is None  # fits: untiled
    for budget in (len(x) // 2, len(x) // 4):
        s = plan_tile_size(x.coords, budget, halo=halo, align=al)
        assert s % al == 0 and s >= halo
        assert max(len(t.members) for t in iter_tiles(x.coords, s, halo)) <= budget
    with pytest.raises(ValueError, match="budget 10 too small"):
        plan_tile_size(x.coords, 10, halo=halo, align=al)


def _head_and_voxels():
    head = VoxelHead(HeadConfig.preset("tiny").override(["unet.backend=torch"]))
    _randomize(head.unet)
    _randomize(head.decoder, seed=1)
    g = torch.Generator().manual_seed(2)
    P = 20000
    p = torch.rand(P, 3, generator=g) * torch.tensor([6.0, 1.0, 0.4])
    cloud = PointCloud(p, torch.rand(P, 3, generator=g), torch.randn(P, 8, generator=g),
                       torch.rand(P, generator=g) * 0.9 + 0.1)
    return head, voxelize(cloud, 0.05)


def test_refine_tiled_and_decode_chunked_equal_the_head():
    head, v = _head_and_voxels()
    with torch.no_grad():
        ref = head.refine(v)
        assert torch.equal(refine_tiled(head, v), ref)  # no budget: untiled, identical
        assert torch.equal(refine_tiled(head, v, max_voxels=len(v)), ref)
        budget = len(v) // 3
        s = plan_tile_size(v.coords, budget, halo=unet_halo(head.unet), align=2)
        assert s is not None and len(list(iter_tiles(v.coords, s, 8))) > 2
        got = refine_tiled(head, v, max_voxels=budget)
        assert float((got - ref).abs().max()) <= 3e-5
        assert float((refine_tiled(head, v, tile_size=8) - ref).abs().max()) <= 3e-5
        d_ref = head.decode(ref, v)
        d = decode_chunked(head.decoder, ref, v, max_voxels=1000)
    assert torch.equal(d.voxel, d_ref.voxel) and torch.equal(d.child, d_ref.child)
    for name in ("means", "quats", "scales", "opacities", "sh"):
        a, b = getattr(d.gaussians, name), getattr(d_ref.gaussians, name)
        assert a.shape == b.shape and float((a - b).abs().max()) <= 1e-5, name


def test_refine_decode_tiled_equals_the_untiled_head():
    """U-Net and decoder fused per tile: the untiled Gaussians, voxel-major, each voxel's rows in place."""
    head, v = _head_and_voxels()
    with torch.no_grad():
        ref = head.decode(head.refine(v), v)
        same = refine_decode_tiled(head, v)  # no budget: the untiled call
        budget = len(v) // 3
        s = plan_tile_size(v.coords, budget, halo=unet_halo(head.unet), align=2)
        assert s is not None and len(list(iter_tiles(v.coords, s, 8))) > 2
        tiled = refine_decode_tiled(head, v, max_voxels=budget)
        small = refine_decode_tiled(head, v, tile_size=8)
    for name in ("means", "quats", "scales", "opacities", "sh"):
        assert torch.equal(getattr(same.gaussians, name), getattr(ref.gaussians, name)), name
    for d in (tiled, small):
        assert torch.equal(d.voxel, ref.voxel) and torch.equal(d.child, ref.child)
        for name in ("means", "quats", "scales", "opacities", "sh"):
            a, b = getattr(d.gaussians, name), getattr(ref.gaussians, name)
            tol = 1e-4 * (1 + float(b.abs().max()))
            assert a.shape == b.shape and float((a - b).abs().max()) <= tol, name


def test_global_normalisation_is_refused():
    class BN(nn.Module):
        def __init__(self):
            super().__init__()
            self.bn = nn.BatchNorm1d(3)

        def forward(self, x):
            return x.replace(self.bn(x.feats))

    x = _grid(shape=(40, 8, 8), dtype=torch.float32)
    m = BN()
    with pytest.raises(ValueError, match="training mode"):
        run_tiled(m, x, 8, 0)
    m.eval()  # per-voxel affine in eval mode: exact
    with torch.no_grad():
        assert float((run_tiled(m, x, 8, 0).feats - m(x).feats).abs().max()) <= 1e-6


def test_bad_arguments():
    x = _grid(shape=(10, 4, 4))
    with pytest.raises(ValueError, match="tile_size"):
        list(iter_tiles(x.coords, 0, 2))
    with pytest.raises(ValueError, match="halo"):
        list(iter_tiles(x.coords, 4, -1))
    with pytest.raises(ValueError, match="coords must be"):
        list(iter_tiles(x.coords[:, 2:], 4, 1))


@pytest.mark.skipif(not (spconv_backend.available() and torch.cuda.is_available()),
                    reason="needs spconv on CUDA")
def test_tiled_equals_untiled_spconv_cuda():
    u = _unet([4, 6, 8], dtype=torch.float32).cuda()
    x = _grid(dtype=torch.float32)
    x = SparseTensor.from_coords(x.feats.cuda(), x.coords.cuda(), backend="spconv")
    with torch.no_grad():
        ref = u(x).feats
        got = run_unet_tiled(u, x, 12).feats
    assert float((got - ref).abs().max()) <= 1e-4
