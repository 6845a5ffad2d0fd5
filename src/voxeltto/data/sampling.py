"""Training clips: frame-gap rules, context/target split, weighted dataset mixing, torch datasets.

A clip is ``n`` frames (``min_frames``..``max_frames``) of one scene. Its first and last frame
are ``span`` indices apart with ``span`` drawn uniformly in the source's (min, max) frame gap
(clipped to the scene length, and at least n - 1); the other frames are distinct indices drawn
uniformly inside that interval; all sorted. Context views are spread evenly over the clip
(always the first and the last); the rest are targets.

Determinism: clip ``i`` depends only on (seed, i) -- not on the worker or rank that builds it --
so a run is reproducible for any number of workers or GPUs. :class:`ClipIterableDataset`
shards the index stream by rank and worker; :class:`ClipDataset` is map-style (use it with a
``DistributedSampler``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from voxeltto.core.config import Config, register_preset
from voxeltto.core.errors import ConfigError, InputError, VoxelTTOWarning

from .datasets.base import SceneDataset
from .procedural import SCENE_KINDS, TRAJECTORY_KINDS, make_scene, make_trajectory, render_views
from .views import Views

__all__ = [
    "Clip",
    "ClipSource",
    "ClipSampler",
    "ClipDataset",
    "ClipIterableDataset",
    "ProceduralDataset",
    "sample_frame_indices",
    "split_context_target",
    "collate_clips",
]


def sample_frame_indices(
    num_frames: int, n: int, gap: tuple[int, int], rng: np.random.Generator
) -> list[int]:
    """``n`` sorted distinct frame indices whose first-to-last distance lies in ``gap`` (clipped
    to what the scene allows; never below n - 1)."""
    if n < 1:
        raise ConfigError(f"need at least one frame, got n={n}")
    if num_frames < n:
        raise InputError(f"scene has {num_frames} frames, fewer than the {n} requested")
    gmin, gmax = int(gap[0]), int(gap[1])
    if gmin < 0 or gmax < gmin:
        raise ConfigError(f"frame gap must satisfy 0 <= min <= max, got {gap}")
    if n == 1:
        return [int(rng.integers(0, num_frames))]
    lo = max(gmin, n - 1)
    hi = min(gmax, num_frames - 1)
    if lo > hi:  # the scene is shorter than the minimum gap: use all of it
        lo = hi = num_frames - 1
    span = int(rng.integers(lo, hi + 1))
    start = int(rng.integers(0, num_frames - span))
    inner = rng.choice(np.arange(start + 1, start + span), size=n - 2, replace=False) if n > 2 else []
    return sorted([start, start + span, *map(int, inner)])


def split_context_target(
    n: int, n_context: int, *, targets_include_context: bool = False
) -> tuple[list, list]:
    """Context positions spread evenly over 0..n-1 (first and last included) and the targets."""
    if not 1 <= n_context <= n:
        raise ConfigError(f"n_context must be in 1..{n}, got {n_context}")
    if n_context == 1:
        ctx = [0]
    else:
        ctx = sorted({round(i * (n - 1) / (n_context - 1)) for i in range(n_context)})
    tgt = [i for i in range(n) if targets_include_context or i not in ctx]
    return ctx, tgt


@dataclass
class Clip:
    """One training example: views (resized), context/target positions into them, provenance."""

    views: Views
    context: list[int]
    target: list[int]
    source: str
    scene: str
    frame_indices: list[int]
    index: int


@dataclass
class ClipSource:
    """A dataset in the mix: ``weight`` (relative), ``frame_gap`` override, optional scene subset."""

    dataset: SceneDataset
    weight: float = 1.0
    frame_gap: tuple[int, int] | None = None
    scenes: list[str] | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        if not (self.weight >= 0 and math.isfinite(self.weight)):
            raise ConfigError(f"source weight must be finite and >= 0, got {self.weight}")
        self.name = self.name or self.dataset.name
        self.frame_gap = tuple(self.frame_gap or self.dataset.frame_gap)


class ProceduralDataset(SceneDataset):
    """Procedural scenes as a dataset: scene "<kind>-<traj>-<seed>" is a ``frames_per_scene``
    long trajectory rendered at (height, width) on demand (only the requested frames)."""

    name = "procedural"
    frame_gap = (4, 24)
    has_depth = True

    def __init__(
        self,
        num_scenes: int = 1000,
        frames_per_scene: int = 48,
        height: int = 224,
        width: int = 448,
        kinds: tuple[str, ...] = SCENE_KINDS,
        trajectories: tuple[str, ...] = TRAJECTORY_KINDS,
        seed: int = 0,
    ) -> None:
        if num_scenes < 1 or frames_per_scene < 1:
            raise ConfigError("procedural dataset needs at least one scene and one frame")
        self.num_scenes, self.n, self.height, self.width = num_scenes, frames_per_scene, height, width
        self.kinds, self.trajectories, self.seed = tuple(kinds), tuple(trajectories), seed
        nk, nt = len(self.kinds), len(self.trajectories)
        self._scenes = [
            f"{self.kinds[i % nk]}-{self.trajectories[(i // nk) % nt]}-{seed + i}" for i in range(num_scenes)
        ]

    def scenes(self) -> list[str]:
        return self._scenes

    def frames(self, scene: str) -> list[str]:
        return [f"frame_{i:05d}" for i in range(self.n)]

    def num_frames(self, scene: str) -> int:
        return self.n

    def load(self, scene: str, indices=None, *, load_depth: bool = True) -> Views:
        try:
            kind, traj, s = scene.split("-")
            s = int(s)
        except ValueError as e:
            raise InputError(f"procedural: bad scene id {scene!r} (expected kind-trajectory-seed)") from e
        idx = self._pick(self.n, indices, f"procedural/{scene}")
        sc = make_scene(s, kind)
        cams = make_trajectory(sc, self.n, traj, self.height, self.width, seed=s)
        v = render_views(sc, cams[idx])
        v.names = [f"frame_{i:05d}" for i in idx]
        v.meta.update({"dataset": self.name, "scene": scene, "trajectory": traj})
        if not load_depth:
            v.depths = None
        return v


class ClipSampler:
    """Builds clip ``i`` deterministically from (seed, i).

    sources: datasets with weights; frames per clip uniform in [min_frames, max_frames];
    n_context: number of context views (default: all but ``n_target`` with at least one target,
    see :func:`split_context_target`); size: output (H, W) (training 224x448 by default);
    crop: "center" (largest centred crop of the target aspect, then resize) or "random"
    (random window of 80-100 % of that crop, same aspect); on_error: "raise" or "resample"
    (a failing scene is reported with a warning and another clip is drawn).
    """

    def __init__(
        self,
        sources: list[ClipSource] | ClipSource | SceneDataset,
        *,
        min_frames: int = 3,
        max_frames: int = 16,
        n_context: int | None = None,
        targets_include_context: bool = False,
        size: tuple[int, int] | None = (224, 448),
        crop: str = "center",
        seed: int = 0,
        on_error: str = "raise",
        load_depth: bool = True,
    ) -> None:
        if isinstance(sources, SceneDataset):
            sources = [ClipSource(sources)]
        if isinstance(sources, ClipSource):
            sources = [sources]
        if not sources:
            raise ConfigError("ClipSampler needs at least one source")
        if not 1 <= min_frames <= max_frames:
            raise ConfigError(f"need 1 <= min_frames <= max_frames, got {min_frames}, {max_frames}")
        if crop not in ("center", "random"):
            raise ConfigError(f"crop must be 'center' or 'random', got {crop!r}")
        if on_error not in ("raise", "resample"):
            raise ConfigError(f"on_error must be 'raise' or 'resample', got {on_error!r}")
        w = np.array([s.weight for s in sources], dtype=np.float64)
        if w.sum() <= 0:
            raise ConfigError("source weights sum to zero")
        self.sources, self.p = sources, w / w.sum()
        self.min_frames, self.max_frames = min_frames, max_frames
        self.n_context, self.targets_include_context = n_context, targets_include_context
        self.size, self.crop, self.seed, self.on_error, self.load_depth = (
            size,
            crop,
            seed,
            on_error,
            load_depth,
        )
        self._eligible: dict[int, list[tuple[str, int]]] = {}
        self.failures: list[str] = []

    def _scenes(self, k: int) -> list[tuple[str, int]]:
        if k not in self._eligible:
            src = self.sources[k]
            names = src.scenes if src.scenes is not None else src.dataset.scenes()
            el = [(s, src.dataset.num_frames(s)) for s in names]
            el = [(s, n) for s, n in el if n >= self.min_frames]
            if not el:
                raise InputError(f"source {src.name}: no scene has >= {self.min_frames} frames")
            self._eligible[k] = el
        return self._eligible[k]

    def sample(self, index: int) -> Clip:
        for attempt in range(20):
            rng = np.random.default_rng([self.seed, int(index), attempt, 31337])
            try:
                return self._sample(index, rng)
            except ValueError as e:
                if self.on_error == "raise":
                    raise
                self.failures.append(str(e))
                warnings.warn(f"clip {index}: {e}; drawing another", VoxelTTOWarning, stacklevel=2)
        raise InputError(f"clip {index}: 20 attempts failed; last error: {self.failures[-1]}")

    def _sample(self, index: int, rng: np.random.Generator) -> Clip:
        k = int(rng.choice(len(self.sources), p=self.p))
        src = self.sources[k]
        scenes = self._scenes(k)
        scene, nf = scenes[int(rng.integers(0, len(scenes)))]
        n = int(rng.integers(self.min_frames, min(self.max_frames, nf) + 1))
        idx = sample_frame_indices(nf, n, src.frame_gap, rng)
        views = src.dataset.load(scene, idx, load_depth=self.load_depth)
        views = self._fit(views, rng)
        n_ctx = self.n_context if self.n_context is not None else max(1, n - max(1, n // 3))
        ctx, tgt = split_context_target(
            n, min(n_ctx, n), targets_include_context=self.targets_include_context
        )
        views.meta.update({"source": src.name, "frame_indices": idx})
        return Clip(views, ctx, tgt, src.name, scene, idx, int(index))

    def _fit(self, v: Views, rng: np.random.Generator) -> Views:
        if self.size is None:
            return v
        H, W = self.size
        if self.crop == "center":
            return v.center_crop_resize(H, W)
        h, w = v.height, v.width
        ch, cw = (max(1, round(w * H / W)), w) if h * W > w * H else (h, max(1, round(h * W / H)))
        s = float(rng.uniform(0.8, 1.0))
        ch, cw = max(1, round(ch * s)), max(1, round(cw * s))
        top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        return v.crop(top, left, ch, cw).resize(H, W)


@dataclass
class SamplingConfig(Config):
    """The :class:`ClipSampler` settings as a config. Presets: "train" (224x448, random crops) and
    "eval" (8 frames, 336x504: DA3's 504 long side, both sides multiples of 14, centred crop)."""

    min_frames: int = 3
    """Fewest frames per clip; scenes with fewer frames are never drawn."""
    max_frames: int = 16
    """Most frames per clip; a clip's count is uniform in [min_frames, max_frames], clipped to its scene's."""
    n_context: int | None = None
    """Context views per clip, spread evenly over it with the first and last included (None:
    n - max(1, n // 3) of a clip's n frames, so at least one target from 2 frames on)."""
    targets_include_context: bool = False
    """True: every frame of the clip is a target, the context frames too; False: only the other frames."""
    size: list[int] | None = field(default_factory=lambda: [224, 448])
    """Output [H, W] in pixels, reached by a crop to that aspect (``crop``) and a resize (None: the frames as
    loaded, no crop or resize)."""
    crop: str = "center"
    """"center" (the largest centred crop of the output aspect) or "random" (a window of 80-100 % of that
    crop's size at a random place, same aspect), then resized to ``size``."""
    seed: int = 0
    """Clip i depends only on (seed, i): its source, scene, frames and random crop."""
    on_error: str = "raise"
    """"raise" (a failing scene raises) or "resample" (warn, draw another clip; 20 tries at most)."""
    load_depth: bool = True
    """Load the ground-truth depth maps (False: the views come without depth)."""

    def build(self, sources: list[ClipSource] | ClipSource | SceneDataset) -> ClipSampler:
        return ClipSampler(
            sources,
            min_frames=self.min_frames,
            max_frames=self.max_frames,
            n_context=self.n_context,
            targets_include_context=self.targets_include_context,
            size=None if self.size is None else (int(self.size[0]), int(self.size[1])),
            crop=self.crop,
            seed=self.seed,
            on_error=self.on_error,
            load_depth=self.load_depth,
        )


@register_preset("train")
def _train_preset() -> SamplingConfig:
    return SamplingConfig(crop="random")


@register_preset("eval")
def _eval_preset() -> SamplingConfig:
    return SamplingConfig(min_frames=8, max_frames=8, size=[336, 504], crop="center", on_error="raise")


def _rank_world(rank: int | None, world: int | None) -> tuple[int, int]:
    if rank is None or world is None:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} outside world size {world}")
    return rank, world


class ClipDataset(torch.utils.data.Dataset):
    """Map-style: item i of epoch e is clip ``e * length + i``."""

    def __init__(self, sampler: ClipSampler, length: int, epoch: int = 0) -> None:
        if length < 1:
            raise ValueError("length must be positive")
        self.sampler, self.length, self.epoch = sampler, length, epoch

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> Clip:
        if not 0 <= i < self.length:
            raise IndexError(i)
        return self.sampler.sample(self.epoch * self.length + i)


class ClipIterableDataset(torch.utils.data.IterableDataset):
    """Stream of clips ``start, start + 1, ...`` (``num_clips`` of them, or endless when None),
    sharded round-robin over (rank, worker): every index is built exactly once. ``rank`` and
    ``world_size`` default to torch.distributed's when it is initialised."""

    def __init__(
        self,
        sampler: ClipSampler,
        num_clips: int | None = None,
        start: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
    ) -> None:
        super().__init__()
        self.sampler, self.num_clips, self.start, self.rank, self.world_size = (
            sampler,
            num_clips,
            start,
            rank,
            world_size,
        )

    def shard(self) -> tuple[int, int]:
        """(this shard's id, number of shards) for the current rank and DataLoader worker."""
        rank, world = _rank_world(self.rank, self.world_size)
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        return rank * nw + wid, world * nw

    def __iter__(self):
        sid, ns = self.shard()
        i = self.start + sid
        end = None if self.num_clips is None else self.start + self.num_clips
        while end is None or i < end:
            yield self.sampler.sample(i)
            i += ns


def collate_clips(clips: list[Clip]) -> list[Clip]:
    """DataLoader collate_fn: clips differ in frame count, so a batch is a list."""
    return list(clips)
