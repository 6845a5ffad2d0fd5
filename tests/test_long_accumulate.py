"""Streaming voxel accumulation over windows (issue 19): windows in any order == one pass.

Tolerances: float64 inputs, rtol = atol = 1e-12 (only the float64 summation order differs);
float32 inputs, rtol = atol = 1e-6 (float64 sums cast to float32: at most one ulp apart).
Grid indices, counts and min confidences are compared exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from voxeltto.head.lift import PointCloud
from voxeltto.head.voxelize import VoxelAccumulator, voxel_keys, voxelize

torch.set_num_threads(1)

VS = 0.25
FIELDS = ("centers", "colors", "feats", "weight_sum")


def _points(n, c=5, seed=0, dtype=torch.float64, lo=-1.0, hi=1.0):
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(n, 3, generator=g, dtype=torch.float64) * (hi - lo) + lo).to(dtype)
    a = torch.rand(n, 3, generator=g, dtype=torch.float64).to(dtype)
    f = torch.randn(n, c, generator=g, dtype=torch.float64).to(dtype)
    w = (torch.rand(n, generator=g, dtype=torch.float64) * 0.99 + 0.01).to(dtype)
    return p, a, f, w


def _cat(windows):
    return PointCloud(*(torch.cat([w[i] for w in windows]) for i in range(4)))


def _accumulate(windows, vs=VS):
    acc = VoxelAccumulator(vs)
    for w in windows:
        acc.add_points(*w)
    return acc


def _assert_same(v, ref, tol):
    assert v.voxel_size == ref.voxel_size
    assert torch.equal(v.coords, ref.coords)
    assert torch.equal(v.counts, ref.counts)
    assert torch.equal(v.conf, ref.conf)  # a min is exact in any order
    for name in FIELDS:
        got, want = getattr(v, name), getattr(ref, name)
        assert got.dtype == want.dtype, name
        torch.testing.assert_close(got, want, rtol=tol, atol=tol, msg=name)


def _oracle(p, a, f, w, vs):
    """Independent numpy computation of the weighted voxel means (float64, np.add.at)."""
    p, a, f, w = (x.double().numpy() for x in (p, a, f, w))
    grid = np.floor(p / vs).astype(np.int64)
    uniq, inv = np.unique(grid, axis=0, return_inverse=True)  # lexicographic (x, y, z)
    inv = inv.reshape(-1)
    V = len(uniq)
    wsum = np.zeros(V)
    np.add.at(wsum, inv, w)
    out = {}
    for name, x in (("centers", p), ("colors", a), ("feats", f)):
        s = np.zeros((V, x.shape[1]))
        np.add.at(s, inv, w[:, None] * x)
        out[name] = s / wsum[:, None]
    mins = np.full(V, np.inf)
    np.minimum.at(mins, inv, w)
    counts = np.bincount(inv, minlength=V)
    return uniq, out, wsum, mins, counts


def test_one_pass_matches_independent_oracle():
    p, a, f, w = _points(4000)
    v = voxelize(PointCloud(p, a, f, w), VS)
    coords, means, wsum, mins, counts = _oracle(p, a, f, w, VS)
    assert 100 < len(v) < 4000  # voxels merge points
    np.testing.assert_array_equal(v.coords.numpy(), coords)
    np.testing.assert_array_equal(v.counts.numpy(), counts)
    np.testing.assert_array_equal(v.conf.numpy(), mins)
    np.testing.assert_allclose(v.weight_sum.numpy(), wsum, rtol=1e-12, atol=1e-12)
    for name, x in means.items():
        np.testing.assert_allclose(getattr(v, name).numpy(), x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-6)])
def test_windows_in_any_order_equal_one_pass(dtype, tol):
    p, a, f, w = _points(6000, dtype=dtype, seed=1)
    ref = voxelize(PointCloud(p, a, f, w), VS)
    bounds = [0, 700, 1900, 1901, 3500, 6000]  # unequal windows, one of a single point
    windows = [tuple(x[s:e] for x in (p, a, f, w)) for s, e in zip(bounds[:-1], bounds[1:])]
    g = torch.Generator().manual_seed(7)
    orders = [list(range(5)), list(range(5))[::-1]]
    orders += [torch.randperm(5, generator=g).tolist() for _ in range(3)]
    for order in orders:
        v = _accumulate([windows[i] for i in order]).result()
        _assert_same(v, ref, tol)
    # the points shuffled across windows as well
    perm = torch.randperm(6000, generator=g)
    shuffled = [tuple(x[perm[s:e]] for x in (p, a, f, w)) for s, e in zip(bounds[:-1], bounds[1:])]
    _assert_same(_accumulate(shuffled).result(), ref, tol)
    # float64 state: the chunked result is within float64 rounding of the one pass
    if dtype == torch.float64:
        v = _accumulate(windows).result()
        rel = ((v.centers - ref.centers).abs() / ref.centers.abs().clamp_min(1e-3)).max()
        assert float(rel) < 1e-14


def test_empty_windows_anywhere():
    p, a, f, w = _points(500, seed=2)
    empty = tuple(x[:0] for x in (p, a, f, w))
    ref = voxelize(PointCloud(p, a, f, w), VS)
    v = _accumulate([empty, (p[:200], a[:200], f[:200], w[:200]), empty, empty,
                     (p[200:], a[200:], f[200:], w[200:]), empty]).result()
    _assert_same(v, ref, 1e-12)
    # only empty windows: an empty grid with the right widths and dtypes
    acc = _accumulate([empty, empty])
    e = acc.result()
    assert len(e) == 0 and e.feats.shape == (0, 5) and e.centers.dtype == torch.float64
    assert acc.num_voxels == 0 and acc.state_nbytes() == 0


def test_window_of_only_new_voxels_interleaves_in_key_order():
    # window A fills the even x slabs, window B the odd ones: disjoint voxel sets whose keys interleave
    p, a, f, w = _points(2000, seed=3, lo=0.0, hi=2.0)
    slab = torch.floor(p[:, 0] / VS).long()
    A, B = slab % 2 == 0, slab % 2 == 1
    acc = _accumulate([tuple(x[A] for x in (p, a, f, w))])
    nA = acc.num_voxels
    acc.add_points(*(x[B] for x in (p, a, f, w)))
    v = acc.result()
    ref = voxelize(PointCloud(p, a, f, w), VS)
    _assert_same(v, ref, 1e-12)
    assert len(v) == nA + len(voxelize(PointCloud(*(x[B] for x in (p, a, f, w))), VS))
    keys = voxel_keys(v.coords)
    assert bool((keys[1:] > keys[:-1]).all())  # sorted, no duplicates
    assert set(v.coords[:, 0].remainder(2).tolist()) == {0, 1}


def test_overlapping_windows_count_duplicates_and_state_stays_bounded():
    p, a, f, w = _points(3000, seed=4)
    n = 3000
    K, O = 1000, 250  # windows of K points, O shared with the previous one (like views)
    starts = list(range(0, n - O, K - O))
    windows = [tuple(x[s:min(n, s + K)] for x in (p, a, f, w)) for s in starts]
    ref = voxelize(_cat(windows), VS)  # one pass with the overlap's points included twice
    acc = _accumulate(windows)
    v = acc.result()
    _assert_same(v, ref, 1e-12)
    assert int(v.counts.sum()) == sum(len(x[0]) for x in windows) > n
    # without the duplicates the result is different (the test can fail)
    single = voxelize(PointCloud(p, a, f, w), VS)
    assert not torch.equal(v.counts, single.counts)
    # O(voxels) state: adding the same window again and again does not grow it
    nbytes, nvox = acc.state_nbytes(), acc.num_voxels
    for _ in range(20):
        acc.add_points(*windows[0])
    assert acc.num_voxels == nvox and acc.state_nbytes() == nbytes
    assert nbytes <= nvox * (8 + (1 + 3 + 3 + 5) * 8 + 8 + 8)


def test_views_in_overlapping_windows_equal_one_pass_of_the_windows():
    """The pipeline's use: lift K views at a time with O overlapping, stream each window."""
    from test_voxelize import _scene
    from voxeltto.head.lift import lift_points
    from voxeltto.head.voxelize import lift_and_voxelize

    depth, conf, images, feats, cams = _scene(n=7, seed=5)
    wins = [[0, 1, 2], [2, 3, 4], [4, 5, 6]]
    acc = VoxelAccumulator(0.05)
    for idx in reversed(wins):  # order does not matter
        c = lift_points(depth[idx], conf[idx], images[idx], feats[idx], cams[idx])
        acc.add_points(c.points, c.colors, c.feats, c.weights)
    flat = [i for idx in wins for i in idx]
    ref = lift_and_voxelize(depth[flat], conf[flat], images[flat], feats[flat], cams[flat], 0.05)
    _assert_same(acc.result(), ref, 1e-6)  # float32 views


def test_bad_windows_raise_clear_errors():
    p, a, f, w = _points(100, c=4, seed=6)
    acc = VoxelAccumulator(VS)
    acc.add_points(p, a, f, w)
    with pytest.raises(ValueError, match="width 3, earlier windows 4"):
        acc.add_points(p, a, f[:, :3], w)
    with pytest.raises(ValueError, match="feature width changed"):  # the PointCloud entry too
        acc.add(PointCloud(p, a, f[:, :3], w))
    with pytest.raises(ValueError, match="colors must have shape"):
        acc.add_points(p, a[:-1], f, w)
    with pytest.raises(ValueError, match="weights must have shape"):
        acc.add_points(p, a, f, w[:, None])
    with pytest.raises(ValueError, match="points must be"):
        acc.add_points(p[:, :2], a, f, w)
    with pytest.raises(ValueError, match="earlier windows torch.float64"):
        acc.add_points(p.float(), a.float(), f.float(), w.float())
    with pytest.raises(ValueError, match="weights is torch.float32"):
        acc.add_points(p, a, f, w.float())
    bad = p.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        acc.add_points(bad, a, f, w)
    with pytest.raises(ValueError, match="positive"):
        acc.add_points(p, a, f, torch.zeros_like(w))
    # nothing of the rejected windows reached the state
    _assert_same(acc.result(), voxelize(PointCloud(p, a, f, w), VS), 1e-12)


def test_merged_accumulators_equal_one_accumulator():
    """``merge`` (the ranks' accumulators on rank 0): two accumulators of disjoint window sets merged
    == one accumulator of all windows == the independent oracle; an empty one merges as nothing;
    mismatched layouts are refused."""
    wins = [_points(400, seed=s) for s in range(4)]
    a, b = _accumulate(wins[0::2]), _accumulate(wins[1::2])
    a.merge(b)
    a.merge(VoxelAccumulator(VS))  # a rank without a window
    _assert_same(a.result(), _accumulate(wins).result(), 1e-12)
    _, want, _, _, _ = _oracle(*(torch.cat([w[i] for w in wins]) for i in range(4)), VS)
    got = a.result()
    np.testing.assert_allclose(got.centers.numpy(), want["centers"], rtol=1e-12, atol=1e-12)
    empty = VoxelAccumulator(VS)
    empty.merge(b)  # into an accumulator that never saw a point
    _assert_same(empty.result(), b.result(), 0)
    with pytest.raises(ValueError, match="voxel sizes differ"):
        a.merge(_accumulate(wins[:1], vs=0.5))
    with pytest.raises(ValueError, match="layouts"):
        a.merge(_accumulate([_points(10, c=3)]))
