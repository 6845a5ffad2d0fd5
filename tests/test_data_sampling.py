"""Clip sampling: gap rules, context/target split, weighted mixing, determinism, sharding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from voxeltto.data import (
    ClipDataset,
    ClipIterableDataset,
    ClipSampler,
    ClipSource,
    ProceduralDataset,
    collate_clips,
    sample_frame_indices,
    split_context_target,
)
from voxeltto.data.datasets.base import SceneDataset
from voxeltto.data.procedural import procedural_views


class _Fake(SceneDataset):
    """In-memory scenes of given lengths; frames are tiny constant images (value = frame index)."""

    name = "fake"
    frame_gap = (5, 10)

    def __init__(self, lengths: dict[str, int], name: str = "fake") -> None:
        self.lengths, self.name = lengths, name
        self.base = procedural_views(0, 1, 12, 24, "object", "orbit")

    def scenes(self):
        return sorted(self.lengths)

    def frames(self, scene):
        return [str(i) for i in range(self.lengths[scene])]

    def load(self, scene, indices=None, *, load_depth=True):
        idx = self._pick(self.lengths[scene], indices, scene)
        v = self.base.select([0] * len(idx))
        v.images = torch.stack([torch.full((3, 12, 24), i / 1000.0) for i in idx])
        v.names = [f"{scene}:{i}" for i in idx]
        return v


def test_gap_rules_hold_for_many_draws():
    rng = np.random.default_rng(0)
    for _ in range(500):
        nf, n = int(rng.integers(16, 200)), int(rng.integers(3, 17))
        g0 = int(rng.integers(0, 30))
        g1 = g0 + int(rng.integers(0, 40))
        idx = sample_frame_indices(nf, n, (g0, g1), rng)
        span = idx[-1] - idx[0]
        assert len(idx) == n and len(set(idx)) == n and idx == sorted(idx)
        assert 0 <= idx[0] and idx[-1] < nf
        lo, hi = max(g0, n - 1), min(g1, nf - 1)
        if lo <= hi:
            assert lo <= span <= hi
        else:
            assert span == nf - 1


def test_gap_bounds_are_reached():
    rng = np.random.default_rng(1)
    spans = {(lambda x: x[-1] - x[0])(sample_frame_indices(100, 3, (4, 6), rng)) for _ in range(300)}
    assert spans == {4, 5, 6}


def test_gap_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="fewer than"):
        sample_frame_indices(2, 3, (1, 5), rng)
    with pytest.raises(ValueError, match="frame gap"):
        sample_frame_indices(20, 3, (5, 2), rng)


def test_context_target_split():
    assert split_context_target(8, 3) == ([0, 4, 7], [1, 2, 3, 5, 6])  # round(3.5) = 4 (banker's)
    assert split_context_target(5, 2) == ([0, 4], [1, 2, 3])
    ctx, tgt = split_context_target(4, 2, targets_include_context=True)
    assert ctx == [0, 3] and tgt == [0, 1, 2, 3]
    with pytest.raises(ValueError):
        split_context_target(3, 4)


def test_sampler_deterministic_and_independent_of_order():
    ds = _Fake({"a": 40, "b": 60})
    s1 = ClipSampler(ds, size=(12, 24), seed=3)
    s2 = ClipSampler(ds, size=(12, 24), seed=3)
    a = [s1.sample(i) for i in range(6)]
    b = [s2.sample(i) for i in reversed(range(6))][::-1]
    for x, y in zip(a, b):
        assert x.scene == y.scene and x.frame_indices == y.frame_indices and x.views.names == y.views.names
        assert torch.equal(x.views.images, y.views.images)
    c = ClipSampler(ds, size=(12, 24), seed=4)
    assert [c.sample(i).frame_indices for i in range(6)] != [x.frame_indices for x in a]


def test_sampler_frames_gap_and_split():
    ds = _Fake({"a": 100})
    s = ClipSampler(ds, min_frames=3, max_frames=6, size=(12, 24), seed=0)
    for i in range(30):
        c = s.sample(i)
        n = len(c.frame_indices)
        assert 3 <= n <= 6 and len(c.views) == n
        assert 5 <= c.frame_indices[-1] - c.frame_indices[0] <= 10  # the dataset's frame_gap
        assert sorted(c.context + c.target) == list(range(n)) and c.context[0] == 0 and c.context[-1] == n - 1
        assert c.views.names == [f"a:{j}" for j in c.frame_indices]


def test_mixing_weights():
    a, b = _Fake({"x": 30}, "A"), _Fake({"y": 30}, "B")
    s = ClipSampler([ClipSource(a, 3.0), ClipSource(b, 1.0)], size=None, seed=0, min_frames=3, max_frames=3)
    names = [s.sample(i).source for i in range(400)]
    frac = names.count("A") / len(names)
    assert 0.68 < frac < 0.82  # expected 0.75
    s0 = ClipSampler([ClipSource(a, 1.0), ClipSource(b, 0.0)], size=None, seed=0)
    assert {s0.sample(i).source for i in range(30)} == {"A"}
    with pytest.raises(ValueError, match="weight"):
        ClipSource(a, -1.0)


def test_short_scenes_are_not_drawn_and_resize_updates_intrinsics():
    ds = _Fake({"short": 2, "long": 20})
    s = ClipSampler(ds, size=(6, 6), seed=1)
    for i in range(10):
        c = s.sample(i)
        assert c.scene == "long"
        assert c.views.images.shape[-2:] == (6, 6)
        K0 = ds.base.cameras.K[0]
        # 12x24 -> centre 12x12 (left 6) -> 6x6
        assert torch.allclose(c.views.cameras.K[0, 0, 2], (K0[0, 2] - 6) * 0.5)


def test_iterable_dataset_shards_cover_each_index_once():
    ds = _Fake({"a": 50})
    s = ClipSampler(ds, size=None, seed=0)
    seen = []
    for rank in range(2):
        it = ClipIterableDataset(s, num_clips=9, rank=rank, world_size=2)
        seen += [c.index for c in it]
    assert sorted(seen) == list(range(9))
    # a DataLoader with workers builds exactly the same clips as a plain loop
    loader = torch.utils.data.DataLoader(ClipIterableDataset(s, num_clips=6), batch_size=None, num_workers=2)
    by_loader = {c.index: c.frame_indices for c in loader}
    assert by_loader == {i: s.sample(i).frame_indices for i in range(6)}


def test_map_dataset_epochs():
    s = ClipSampler(_Fake({"a": 50}), size=None, seed=0)
    d = ClipDataset(s, length=4)
    e0 = [d[i].index for i in range(4)]
    d.set_epoch(1)
    assert e0 == [0, 1, 2, 3] and [d[i].index for i in range(4)] == [4, 5, 6, 7]
    assert collate_clips([d[0]])[0].index == 4


def test_procedural_source_renders_requested_frames():
    pd = ProceduralDataset(
        num_scenes=2, frames_per_scene=20, height=12, width=24, kinds=("object",), trajectories=("orbit",)
    )
    s = ClipSampler(pd, min_frames=3, max_frames=3, size=(12, 24), seed=0)
    c = s.sample(0)
    full = pd.load(c.scene)
    ref = full.select(c.frame_indices)
    assert torch.allclose(c.views.images, ref.images) and torch.allclose(c.views.cameras.w2c, ref.cameras.w2c)


def test_resample_on_error_is_explicit():
    class Broken(_Fake):
        def load(self, scene, indices=None, *, load_depth=True):
            if scene == "bad":
                raise ValueError("corrupt frame")
            return super().load(scene, indices)

    ds = Broken({"bad": 30, "good": 30})
    with pytest.raises(ValueError, match="corrupt"):
        for i in range(20):
            ClipSampler(ds, size=None, seed=0).sample(i)
    s = ClipSampler(ds, size=None, seed=0, on_error="resample")
    with pytest.warns(UserWarning, match="corrupt"):
        clips = [s.sample(i) for i in range(20)]
    assert {c.scene for c in clips} == {"good"} and s.failures


def test_sampling_config_round_trip_and_build(tmp_path):
    from voxeltto.data.sampling import SamplingConfig

    cfg = SamplingConfig.preset("train").override(["min_frames=4", "max_frames=5", "size=[12,24]"])
    cfg.save(tmp_path / "s.yaml")
    assert SamplingConfig.load(tmp_path / "s.yaml") == cfg
    s = cfg.build(_Fake({"a": 40}))
    c = s.sample(0)
    assert 4 <= len(c.views) <= 5 and c.views.images.shape[-2:] == (12, 24)
    assert SamplingConfig.preset("eval").size == [336, 504]
