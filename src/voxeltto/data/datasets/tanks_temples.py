"""Tanks and Temples (Knapitsch et al., SIGGRAPH 2017) as used by 3DGS evaluations.

Layout (the ``tandt_db.zip`` of Kerbl et al. 2023, one COLMAP reconstruction per scene)::

    <root>/<scene>/images/00001.jpg
    <root>/<scene>/sparse/0/cameras.bin   PINHOLE (undistorted), images.bin, points3D.bin

Frames are sorted by name; ``meta["test_indices"]`` marks every ``llffhold``-th frame (8), the
3DGS test split. COLMAP's pixel convention is ours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from voxeltto.core import backproject_depth
from voxeltto.io.colmap import ColmapPoints, cameras_to_model, read_model, write_model
from voxeltto.io.images import natural_key, save_image

from ..inputs import load_colmap_views
from ..views import Views
from .base import SceneDataset, register_dataset

__all__ = ["TanksAndTemples", "write_tanks_temples_copy"]


@register_dataset
class TanksAndTemples(SceneDataset):
    name = "tanks_temples"
    frame_gap = (4, 24)
    has_depth = False

    def __init__(self, root, llffhold: int = 8) -> None:
        super().__init__(root)
        self.llffhold = llffhold
        self._names: dict[str, list[str]] = {}

    def scenes(self) -> list[str]:
        return sorted(
            p.name for p in self.root.iterdir() if (p / "sparse").is_dir() and (p / "images").is_dir()
        )

    def frames(self, scene: str) -> list[str]:
        self._check_scene(scene)
        if scene not in self._names:
            m = read_model(self.root / scene / "sparse" / "0", points=False)
            self._names[scene] = sorted((im.name for im in m.images.values()), key=natural_key)
        return self._names[scene]

    def load(self, scene: str, indices=None, *, load_depth: bool = True) -> Views:
        names = self.frames(scene)
        idx = self._pick(len(names), indices, f"tanks_temples/{scene}")
        files = [self.root / scene / "images" / names[i] for i in idx]
        v = load_colmap_views(files, self.root / scene / "sparse" / "0")
        order = {n: k for k, n in enumerate(v.names)}
        v = v.select([order[names[i]] for i in idx])
        v.meta.update(
            {
                "dataset": self.name,
                "scene": scene,
                "test_indices": [k for k, i in enumerate(idx) if i % self.llffhold == 0],
            }
        )
        return v

    def points(self, scene: str) -> ColmapPoints:
        """The sparse SfM points (xyz, rgb) of the scene."""
        self._check_scene(scene)
        return read_model(self.root / scene / "sparse" / "0").points


def write_tanks_temples_copy(
    views: Views, root: str | Path, scene: str = "truck", *, n_points: int = 200, seed: int = 0
) -> Path:
    """Write ``views`` as a 3DGS-style T&T scene: JPGs and a binary PINHOLE model whose points3D
    are samples of the views' depth (with their colours)."""
    d = Path(root) / scene
    names = [f"{i + 1:05d}.jpg" for i in range(len(views))]
    for i, n in enumerate(names):
        save_image(d / "images" / n, views.images[i], quality=95)
    pts = ColmapPoints.empty()
    if views.depths is not None and n_points > 0:
        rng = np.random.default_rng(seed)
        P = backproject_depth(views.depths.double(), views.cameras.K.double(), views.cameras.w2c.double())
        ok = (views.depths > 0).reshape(-1).numpy()
        flat = P.reshape(-1, 3).numpy()[ok]
        col = views.images.permute(0, 2, 3, 1).reshape(-1, 3).numpy()[ok]
        sel = rng.choice(len(flat), size=min(n_points, len(flat)), replace=False)
        pts = ColmapPoints(
            np.arange(1, len(sel) + 1),
            flat[sel],
            (col[sel] * 255).round().astype(np.uint8),
            np.full(len(sel), 0.5),
            [np.zeros((0, 2), np.int64) for _ in sel],
        )
    write_model(cameras_to_model(views.cameras, names, points=pts), d / "sparse" / "0", binary=True)
    return d
