"""Training clips: a deterministic plan of which clip every rank sees at every step.

The plan for optimizer step ``s`` is a list of ``data.batch_size`` :class:`ClipRef` drawn from a
generator seeded by ``(data.seed, s)`` alone: the source (by the datasets' weights), a clip seed
and a frame count in ``[min_frames, max_frames]``. Rank ``r`` of ``W`` takes clips ``r, r + W, ...``
(:func:`voxeltto.core.distributed.shard`). Because nothing depends on what ran before, the data
position of a run is just its step counter: a resumed run, or a run on a different number of
ranks, sees exactly the same clips.

Validation clips come from a separate seed stream (:data:`VAL_SEED_OFFSET`), never drawn for
training.

Sources: ``toy`` (:mod:`voxeltto.train.toy`), ``procedural`` (:func:`voxeltto.data.procedural_views`,
scene kind picked by the clip seed), ``views``: a folder of ``*.safetensors`` files written by
:meth:`Views.save`, one scene each, from which a clip takes an ordered random subset of frames,
centre-cropped and resized to the training size; and any dataset registered in
:mod:`voxeltto.data.datasets` (``dl3dv``, ``scannetpp``, ``arkitscenes``, ``infinigen``, ...),
whose clips come from :class:`voxeltto.data.sampling.ClipSampler` with that dataset's frame-gap
rule.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from voxeltto.core.errors import UserError
from voxeltto.data import procedural_views  # noqa: F401 (fail early if missing)
from voxeltto.data.datasets import DATASETS, get_dataset
from voxeltto.data.procedural import STYLES
from voxeltto.data.sampling import ClipSampler
from voxeltto.data.sampling import ClipSource as DataSource
from voxeltto.data.views import Views

from .config import ConfigError, DataConfig, DatasetSpec
from .toy import toy_views

__all__ = ["ClipRef", "ClipSource", "build_sources", "clip_plan", "val_plan", "VAL_SEED_OFFSET"]

VAL_SEED_OFFSET = 10_000_019
_SCENE_KINDS = ("room", "object", "outdoor")


@dataclass(frozen=True)
class ClipRef:
    source: int      # index into data.datasets
    seed: int        # clip seed within that source
    n_frames: int
    index: int       # position in the step's global batch (for per-clip RNG seeding)


class ClipSource:
    """Makes the clip ``seed`` with ``n_frames`` views at ``height`` x ``width``."""

    name = "source"

    def clip(self, seed: int, n_frames: int, height: int, width: int) -> Views:  # pragma: no cover
        raise NotImplementedError


class ToySource(ClipSource):
    name = "toy"

    def clip(self, seed: int, n_frames: int, height: int, width: int) -> Views:

        return toy_views(seed, n_frames, height, width)


class ProceduralSource(ClipSource):
    name = "procedural"

    def __init__(self, cache_dir: str | None = None, scenes: list[str] | None = None, style: str = "flat"):

        if style not in STYLES:
            raise ConfigError(f"procedural style {style!r}: expected one of {list(STYLES)}")
        self.style = style

        self.cache_dir = cache_dir
        self.scenes = tuple(scenes) if scenes else _SCENE_KINDS
        bad = [k for k in self.scenes if k not in _SCENE_KINDS]
        if bad:
            raise ConfigError(f"procedural scenes {bad}: expected a subset of {list(_SCENE_KINDS)}")

    def clip(self, seed: int, n_frames: int, height: int, width: int) -> Views:

        kind = self.scenes[seed % len(self.scenes)]
        return procedural_views(seed, n_frames, height, width, kind=kind, trajectory="video",
                                cache_dir=self.cache_dir, style=self.style)


class ViewsFolderSource(ClipSource):
    name = "views"

    def __init__(self, path: str):
        root = Path(path)
        self.files = sorted(root.glob("*.safetensors"))
        if not self.files:
            raise ConfigError(f"dataset folder {root} has no *.safetensors scene files")

    def clip(self, seed: int, n_frames: int, height: int, width: int) -> Views:
        g = torch.Generator().manual_seed(seed)
        f = self.files[int(torch.randint(len(self.files), (1,), generator=g))]
        views = Views.load(f)
        n = len(views)
        k = min(n_frames, n)
        idx = torch.randperm(n, generator=g)[:k].sort().values
        return views.select(idx).center_crop_resize(height, width)


def _check_readable_dir(spec: DatasetSpec, i: int) -> None:
    p = Path(spec.path or "")
    if not p.exists():
        raise ConfigError(f"data.datasets[{i}] ({spec.kind}): path {p} does not exist")
    if not p.is_dir():
        raise ConfigError(f"data.datasets[{i}] ({spec.kind}): {p} is not a folder")
    if not os.access(p, os.R_OK | os.X_OK):
        raise ConfigError(f"data.datasets[{i}] ({spec.kind}): folder {p} is not readable")


def build_sources(cfg: DataConfig) -> list[ClipSource]:
    """One :class:`ClipSource` per ``cfg.datasets`` entry; bad paths raise :class:`ConfigError`."""
    out: list[ClipSource] = []
    for i, spec in enumerate(cfg.datasets):
        if spec.kind == "toy":
            out.append(ToySource())
        elif spec.kind == "procedural":
            if spec.path is not None:  # optional disk cache
                Path(spec.path).mkdir(parents=True, exist_ok=True)
            out.append(ProceduralSource(spec.path, spec.scenes, spec.style))
        elif spec.kind == "views":
            _check_readable_dir(spec, i)
            out.append(ViewsFolderSource(spec.path))
        else:
            _check_readable_dir(spec, i)
            out.append(_dataset_reader_source(spec, i))
    return out


def _dataset_reader_source(spec: DatasetSpec, i: int) -> ClipSource:
    """A dataset registered in :mod:`voxeltto.data.datasets` (dl3dv, scannetpp, arkitscenes, ...),
    sampled with :class:`voxeltto.data.sampling.ClipSampler` (its per-dataset frame-gap rules, a
    centred crop to the training size)."""

    if spec.kind not in DATASETS:
        raise ConfigError(f"data.datasets[{i}]: unknown dataset kind {spec.kind!r}; readers: "
                          f"{sorted(DATASETS)}, or procedural / views / toy")
    try:
        ds = get_dataset(spec.kind, spec.path)
        n_scenes = len(ds.scenes())
    except (UserError, OSError) as e:  # a bad folder; anything else is a bug and keeps its traceback
        raise ConfigError(f"data.datasets[{i}] ({spec.kind} at {spec.path}): {e}") from None
    if n_scenes == 0:
        raise ConfigError(f"data.datasets[{i}] ({spec.kind} at {spec.path}): no scenes found")
    return ReaderSource(ds)


class ReaderSource(ClipSource):
    """Clip ``seed`` of ``n_frames`` frames = sample ``seed`` of a ClipSampler fixed to that length."""

    def __init__(self, dataset):
        self.dataset = dataset
        self.name = dataset.name
        self._samplers: dict[tuple[int, int, int], object] = {}

    def clip(self, seed: int, n_frames: int, height: int, width: int) -> Views:

        key = (n_frames, height, width)
        if key not in self._samplers:
            self._samplers[key] = ClipSampler(DataSource(self.dataset), min_frames=n_frames,
                                              max_frames=n_frames, size=(height, width), seed=0,
                                              on_error="resample")
        return self._samplers[key].sample(int(seed)).views


def _step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + int(step) * 7_919 + 17) % (2**62))


def clip_plan(cfg: DataConfig, step: int) -> list[ClipRef]:
    """The global batch of optimizer step ``step`` (0-based), the same on every rank."""
    g = _step_generator(cfg.seed, step)
    w = torch.tensor([d.weight for d in cfg.datasets], dtype=torch.float64)
    src = torch.multinomial(w / w.sum(), cfg.batch_size, replacement=True, generator=g)
    seeds = torch.randint(0, 2**31 - 1 - VAL_SEED_OFFSET, (cfg.batch_size,), generator=g)
    frames = torch.randint(cfg.min_frames, cfg.max_frames + 1, (cfg.batch_size,), generator=g)
    return [ClipRef(int(s), int(c), int(f), i) for i, (s, c, f) in enumerate(zip(src, seeds, frames))]


def val_plan(cfg: DataConfig) -> list[ClipRef]:
    """The held-out validation clips: seeds above every training seed, first source first."""
    n_src = len(cfg.datasets)
    return [ClipRef(i % n_src, 2**31 - 1 - VAL_SEED_OFFSET + cfg.seed * 101 + i, cfg.val_frames, i)
            for i in range(cfg.val_clips)]
