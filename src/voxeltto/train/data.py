"""Training clips: a deterministic plan of which clip every rank sees at every step.

The plan for optimizer step ``s`` is a list of ``data.batch_size`` :class:`ClipRef` drawn from a
generator seeded by ``(data.seed, s)`` alone: the source (by the datasets' weights), a clip seed
and a frame count in ``[min_frames, max_frames]``. Rank ``r`` of ``W`` takes clips ``r, r + W, ...``
(:func:`voxeltto.train.distributed.shard`). Because nothing depends on what ran before, the data
position of a run is just its step counter: a resumed run, or a run on a different number of
ranks, sees exactly the same clips.

Validation clips come from a separate seed stream (:data:`VAL_SEED_OFFSET`), never drawn for
training.

Sources: ``toy`` (:mod:`voxeltto.train.toy`), ``procedural`` (:func:`voxeltto.data.procedural_views`,
scene kind and trajectory picked by the clip seed) and ``views``: a folder of ``*.safetensors``
files written by :meth:`Views.save`, one scene each, from which a clip takes an ordered random
subset of frames, centre-cropped and resized to the training size.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from voxeltto.data.views import Views

from .config import ConfigError, DataConfig, DatasetSpec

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
        from .toy import toy_views

        return toy_views(seed, n_frames, height, width)


class ProceduralSource(ClipSource):
    name = "procedural"

    def __init__(self, cache_dir: str | None = None):
        from voxeltto.data import procedural_views  # noqa: F401 (fail early if missing)

        self.cache_dir = cache_dir

    def clip(self, seed: int, n_frames: int, height: int, width: int) -> Views:
        from voxeltto.data import procedural_views

        kind = _SCENE_KINDS[seed % len(_SCENE_KINDS)]
        return procedural_views(seed, n_frames, height, width, kind=kind, trajectory="video",
                                cache_dir=self.cache_dir)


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
            out.append(ProceduralSource(spec.path))
        elif spec.kind == "views":
            _check_readable_dir(spec, i)
            out.append(ViewsFolderSource(spec.path))
        else:
            _check_readable_dir(spec, i)
            out.append(_dataset_reader_source(spec, i))
    return out


def _dataset_reader_source(spec: DatasetSpec, i: int) -> ClipSource:
    """A named dataset (re10k, dl3dv, ...) read through ``voxeltto.data.datasets``, if this build has it.

    Until those readers exist, preprocess a dataset into a ``views`` folder instead.
    """
    try:
        from voxeltto.data import datasets as readers  # type: ignore[attr-defined]
        open_dataset = readers.open_dataset
    except (ImportError, AttributeError):
        raise ConfigError(
            f"data.datasets[{i}]: no reader for dataset kind {spec.kind!r} in this build; convert it to a "
            f"folder of Views files and use kind: views") from None

    ds = open_dataset(spec.kind, spec.path)

    class _Reader(ClipSource):
        name = spec.kind

        def clip(self, seed: int, n_frames: int, height: int, width: int) -> Views:
            g = torch.Generator().manual_seed(seed)
            scene = ds[int(torch.randint(len(ds), (1,), generator=g))]
            k = min(n_frames, len(scene))
            idx = torch.randperm(len(scene), generator=g)[:k].sort().values
            return scene.select(idx).center_crop_resize(height, width)

    return _Reader()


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
