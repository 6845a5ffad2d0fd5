"""A dataset's scene as the evaluation reads it: its frames split into context and test views at
the model's input size."""

from __future__ import annotations

from dataclasses import dataclass

from voxeltto import pipeline
from voxeltto.data.views import Views

from .protocols import (
    FrameSelection,
    select_frames,
)

__all__ = ["load_scene"]


@dataclass
class _Sized:
    """What :func:`pipeline.fit_views` reads of a backend: its longest side and patch size."""

    process_res: int | None
    patch_size: int | None


def load_scene(
    reader, dataset: str, scene: str, sel: FrameSelection, seed: int, backend=None,
    long_side: int | None = None,
) -> tuple[Views, Views | None, dict]:
    """(context views, test views or None, split record) at the backend's input size, or at a
    longest side of ``long_side`` (with the backend's patch size) when given."""
    n = reader.num_frames(scene)
    split = select_frames(n, sel, dataset=dataset, scene=scene, seed=seed)
    idx = split.context + split.test
    views = reader.load(scene, idx, load_depth=bool(getattr(reader, "has_depth", False)))
    if backend is not None:
        sized = backend if long_side is None else _Sized(int(long_side), getattr(backend, "patch_size", 14))
        views, _ = pipeline.fit_views(views, sized)  # the preset's size (or long_side), aspect kept
    k = len(split.context)
    ctx = views.select(list(range(k)))
    test = views.select(list(range(k, len(idx)))) if split.test else None
    names = list(views.names)
    record = {
        "frames": n,
        "context": split.context,
        "test": split.test,
        "context_names": names[:k],
        "test_names": names[k:],
        "size": [views.height, views.width],
    }
    return ctx, test, record
