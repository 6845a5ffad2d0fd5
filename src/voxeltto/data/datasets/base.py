"""Common interface of the dataset readers and their registry.

Every reader is constructed on the dataset root as distributed (layout in its docstring),
lists scenes and frames, and loads any subset of a scene's frames as :class:`Views` in our
conventions (OpenCV w2c, pixel K with centres at +0.5, depth = camera z in metres, 0 = invalid).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar

from voxeltto.core.errors import InputError, InputNotFoundError

from ..views import Views

__all__ = ["SceneDataset", "DATASETS", "register_dataset", "get_dataset"]

DATASETS: dict[str, type[SceneDataset]] = {}


def register_dataset(cls: type[SceneDataset]) -> type[SceneDataset]:
    DATASETS[cls.name] = cls
    return cls


def get_dataset(name: str, root: str | Path, **kw) -> SceneDataset:
    if name not in DATASETS:
        raise InputError(f"unknown dataset {name!r}; known: {sorted(DATASETS)}")
    return DATASETS[name](root, **kw)


class SceneDataset(ABC):
    """A dataset of scenes, each an ordered sequence of frames.

    ``frame_gap``: (min, max) index distance between the first and last frame of a training clip
    that keeps enough overlap at this dataset's frame rate (used by the sampler).
    """

    name: ClassVar[str] = ""
    frame_gap: ClassVar[tuple[int, int]] = (8, 64)
    has_depth: ClassVar[bool] = False

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputNotFoundError(f"{self.name}: dataset root {self.root} is not a folder")

    @abstractmethod
    def scenes(self) -> list[str]:
        """Scene ids, sorted."""

    @abstractmethod
    def frames(self, scene: str) -> list[str]:
        """Frame names of ``scene`` in temporal/capture order."""

    @abstractmethod
    def load(self, scene: str, indices: list[int] | None = None, *, load_depth: bool = True) -> Views:
        """Views of frames ``indices`` (positions in :meth:`frames`; all when None)."""

    def num_frames(self, scene: str) -> int:
        return len(self.frames(scene))

    def _check_scene(self, scene: str) -> None:
        if scene not in self.scenes():
            raise InputError(f"{self.name}: no scene {scene!r} under {self.root}")

    @staticmethod
    def _pick(n: int, indices: list[int] | None, where: str) -> list[int]:
        if indices is None:
            return list(range(n))
        idx = [int(i) for i in indices]
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise InputError(f"{where}: frame indices {bad[:5]} out of range for {n} frames")
        return idx
