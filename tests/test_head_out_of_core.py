"""The fused grid and decoded scene on disk (voxeltto.head.out_of_core) against the in-memory twins:
VoxelAccumulator for the sums, refine_decode_tiled for the Gaussians, matched by voxel key."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from voxeltto.head.config import HeadConfig
from voxeltto.head.head import VoxelHead
from voxeltto.head.lift import PointCloud
from voxeltto.head.out_of_core import SceneOnDisk, SpilledGrid, decode_spilled
from voxeltto.head.tiling import iter_tiles, refine_decode_tiled, unet_halo
from voxeltto.head.voxelize import VoxelAccumulator, voxel_keys

torch.set_num_threads(1)


def _clouds(n=6, P=4000, seed=0, fp=True):
    g = torch.Generator().manual_seed(seed)
    out = []
    for k in range(n):  # overlapping slabs along x, so chunks share voxels
        p = torch.rand(P, 3, generator=g) * torch.tensor([2.0, 1.0, 0.3]) + torch.tensor([0.6 * k, 0.0, 0.0])
        out.append(PointCloud(p, torch.rand(P, 3, generator=g), torch.randn(P, 8, generator=g),
                              torch.rand(P, generator=g) * 0.9 + 0.1,
                              torch.rand(P, generator=g) * 0.01 if fp else None))
    return out


def _grid(tmp_path, clouds, tile, buffer, halo, vs=0.05):
    grid = SpilledGrid(tmp_path / "grid", vs, tile_size=tile, buffer_voxels=buffer)
    for c in clouds:
        grid.add(c)
    grid.finish(halo)
    return grid


def _by_key(v):
    order = torch.argsort(voxel_keys(v.coords))
    return {f: getattr(v, f)[order] for f in ("coords", "centers", "colors", "feats", "conf", "weight_sum",
                                                "counts", "footprint")}


@pytest.mark.parametrize("buffer", [0, 3000])
def test_buckets_hold_the_accumulators_voxels(tmp_path, buffer):
    clouds = _clouds()
    acc = VoxelAccumulator(0.05)
    for c in clouds:
        acc.add(c)
    ref = _by_key(acc.result())
    grid = _grid(tmp_path, clouds, tile=8, buffer=buffer, halo=4)
    assert len(grid.buckets()) > 4
    owns = [grid.bucket_voxels(b)[0] for b in grid.buckets()]
    got = {f: torch.cat([getattr(v, f) for v in owns]) for f in ref}
    got = {f: t[torch.argsort(voxel_keys(got["coords"]))] for f, t in got.items()}
    assert grid.num_voxels == len(ref["coords"])
    for f in ref:
        if buffer == 0 or f in ("coords", "counts", "conf"):  # flushed every add: the same sums in order
            assert torch.equal(got[f], ref[f]), f
        else:  # regrouped at the flushes: float64 order only, below float32's ulp
            assert torch.allclose(got[f], ref[f], rtol=1e-6, atol=1e-7), f
    assert not list((tmp_path / "grid").rglob("part_*.npz"))  # merged and removed


def test_halo_members_are_the_tiles_of_iter_tiles(tmp_path):
    clouds = _clouds(seed=3)
    acc = VoxelAccumulator(0.05)
    for c in clouds:
        acc.add(c)
    v = acc.result()
    grid = _grid(tmp_path, clouds, tile=8, buffer=0, halo=5)
    tiles = {tuple(int(x) for x in t.index[1:]): voxel_keys(v.coords[t.members])
             for t in iter_tiles(v.coords, 8, 5)}
    assert sorted(tiles) == grid.buckets()
    for b in grid.buckets():
        assert torch.equal(voxel_keys(grid.bucket_voxels(b)[1].coords), tiles[b]), b


def _order(key, child):
    """Rows sorted by (voxel key, child); the keys use 63 bits, so no key * 2 + child."""
    by_child = torch.argsort(child, stable=True)
    return by_child[torch.argsort(key[by_child], stable=True)]


def _head():
    head = VoxelHead(HeadConfig.preset("tiny").override(["unet.backend=torch"]))
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():  # non-zero everywhere (the second convs start at zero), so the halo matters
        for p in head.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (0.5 / max(1, p[0].numel())) ** 0.5)
    return head.eval()


def test_decoded_scene_equals_refine_decode_tiled(tmp_path):
    head = _head()
    clouds = _clouds(seed=1)
    acc = VoxelAccumulator(0.05)
    for c in clouds:
        acc.add(c)
    v = acc.result()
    S = 8
    halo = unet_halo(head.unet, S)
    grid = _grid(tmp_path, clouds, tile=S, buffer=0, halo=halo)
    with torch.no_grad():
        ref = refine_decode_tiled(head, v, tile_size=S)
        scene = decode_spilled(head, grid, tmp_path / "scene")
    assert len(scene) == len(ref.voxel) == 2 * len(v)
    # the on-disk rows in bucket order, the reference in voxel-key order: match by (key, child)
    ref_key = voxel_keys(v.coords)[ref.voxel]
    ro, go = _order(ref_key, ref.child), _order(scene.field("key"), scene.field("child"))
    assert torch.equal(ref_key[ro], scene.field("key")[go])
    assert torch.equal(ref.child[ro], scene.field("child")[go])
    g = scene.load()
    for name in ("means", "quats", "scales", "opacities", "sh"):
        a, b = getattr(g, name)[go], getattr(ref.gaussians, name)[ro]
        assert torch.equal(a, b), name
    assert torch.equal(scene.field("conf")[go], v.conf[ref.voxel][ro])
    # one voxel of halo less: the tiles' borders see less context and their outputs move
    short = SpilledGrid(tmp_path / "short", 0.05, tile_size=S, buffer_voxels=0)
    for c in clouds:
        short.add(c)
    short.finish(halo - 1)
    with torch.no_grad():
        g2 = decode_spilled(head, short, tmp_path / "scene2")
    order = _order(g2.field("key"), g2.field("child"))
    assert not torch.equal(g2.load().means[order], g.means[go])


def test_scene_on_disk_round_trip_and_bad_use(tmp_path):
    s = SceneOnDisk(tmp_path / "s")
    from voxeltto.core.gaussians import Gaussians

    rng = np.random.default_rng(0)

    def gs(n):
        return Gaussians(torch.tensor(rng.normal(size=(n, 3)), dtype=torch.float32),
                         torch.tensor(rng.normal(size=(n, 4)), dtype=torch.float32),
                         torch.tensor(rng.random((n, 3)), dtype=torch.float32),
                         torch.tensor(rng.random(n), dtype=torch.float32),
                         torch.tensor(rng.normal(size=(n, 9, 3)), dtype=torch.float32))

    a, b = gs(5), gs(7)
    for g in (a, b):
        n = len(g.means)
        s.append(g, torch.ones(n), torch.arange(n), torch.zeros(n, dtype=torch.long))
    back = s.load()
    assert len(s) == 12 and torch.equal(back.sh, torch.cat([a.sh, b.sh]))
    assert torch.equal(back.means[5:], b.means)
    with pytest.raises(ValueError, match="sh"):
        bad = gs(2)
        bad.sh = bad.sh[:, :4]
        s.append(bad, torch.ones(2), torch.arange(2), torch.zeros(2, dtype=torch.long))
    with pytest.raises(KeyError, match="nope"):
        s.field("nope")
    grid = SpilledGrid(tmp_path / "g", 0.1, tile_size=4)
    with pytest.raises(RuntimeError, match="finish"):
        decode_spilled(_head(), grid, tmp_path / "x")
    grid.add(_clouds(n=1)[0])
    with pytest.raises(ValueError, match="halo"):
        grid.finish(5)
    grid.finish(2)
    with pytest.raises(RuntimeError, match="finished"):
        grid.add(_clouds(n=1)[0])


def test_dense_buckets_run_in_sub_tiles_within_the_budget(tmp_path, monkeypatch):
    """max_voxels below a bucket's members: aligned sub-tiles of the bucket, each U-Net run within
    the budget, the same Gaussians as the whole-bucket runs (float rounding of other row counts)."""
    head = _head()
    clouds = _clouds(seed=2)
    S = 16
    halo = unet_halo(head.unet, S)
    grid = _grid(tmp_path, clouds, tile=S, buffer=0, halo=halo)
    biggest = max(len(grid.bucket_voxels(b)[1]) for b in grid.buckets())
    sizes = []
    real = head.unet.forward
    monkeypatch.setattr(head.unet, "forward", lambda x: (sizes.append(len(x.feats)), real(x))[1])
    budget = int(0.8 * biggest)  # below the densest bucket, above what its smallest sub-tile holds
    with torch.no_grad():
        whole = decode_spilled(head, grid, tmp_path / "whole")
        n_whole = len(sizes)
        sizes.clear()
        split = decode_spilled(head, grid, tmp_path / "split", max_voxels=budget)
    assert len(sizes) > n_whole and max(sizes) <= budget
    a, b = _order(whole.field("key"), whole.field("child")), _order(split.field("key"), split.field("child"))
    assert torch.equal(whole.field("key")[a], split.field("key")[b])
    ga, gb = whole.load(), split.load()
    for name in ("means", "quats", "scales", "opacities", "sh"):
        x, y = getattr(ga, name)[a], getattr(gb, name)[b]
        assert float((x - y).abs().max()) <= 1e-4 * (1 + float(x.abs().max())), name
