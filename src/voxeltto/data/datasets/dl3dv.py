"""DL3DV-10K (Ling et al., CVPR 2024; https://github.com/DL3DV-10K/Dataset).

Layout (960P / 480P releases; the benchmark split adds a ``nerfstudio/`` level)::

    <root>/<scene_hash>/[nerfstudio/]transforms.json    OPENCV model, k1 k2 p1 p2, intrinsics for
                                                        the full-resolution images (w, h),
                                                        file_path "images/frame_00001.png",
                                                        OpenGL camera-to-world
    <root>/<scene_hash>/[nerfstudio/]images_4/frame_00001.png   (also images_2 / images_8 / images)

The reader takes the first existing folder of ``image_folders`` and rescales the intrinsics
to it; distortion is undistorted (same K). No depth. Scenes may sit one level down
(``<root>/<batch>/<scene_hash>``, e.g. 1K/), they are then named "<batch>/<scene_hash>".
"""

from __future__ import annotations

from pathlib import Path

from voxeltto.core.errors import InputError
from voxeltto.io.images import save_image
from voxeltto.io.nerfstudio import read_transforms, write_transforms

from ..inputs import load_nerfstudio_views
from ..views import Views
from .base import SceneDataset, register_dataset

__all__ = ["DL3DV", "write_dl3dv_copy"]


@register_dataset
class DL3DV(SceneDataset):
    name = "dl3dv"
    frame_gap = (8, 48)
    has_depth = False

    def __init__(
        self, root, image_folders: tuple[str, ...] = ("images_4", "images_8", "images_2", "images")
    ) -> None:
        super().__init__(root)
        self.image_folders = image_folders
        self._frames: dict[str, list] = {}

    def _scene_dir(self, p: Path) -> Path | None:
        for d in (p, p / "nerfstudio"):
            if (d / "transforms.json").is_file():
                return d
        return None

    def scenes(self) -> list[str]:
        out = []
        for p in self.root.iterdir():
            if not p.is_dir():
                continue
            if self._scene_dir(p) is not None:
                out.append(p.name)
            else:
                out += [
                    f"{p.name}/{q.name}" for q in p.iterdir() if q.is_dir() and self._scene_dir(q) is not None
                ]
        return sorted(out)

    def _dir(self, scene: str) -> Path:
        self._check_scene(scene)
        return self._scene_dir(self.root / scene)

    def _folder(self, d: Path) -> str:
        for f in self.image_folders:
            if (d / f).is_dir():
                return f
        raise InputError(f"dl3dv: {d} has none of the image folders {self.image_folders}")

    def frames(self, scene: str) -> list[str]:

        if scene not in self._frames:
            d = self._dir(scene)
            frames, _ = read_transforms(d / "transforms.json")
            self._frames[scene] = [Path(f.rel_path).name for f in frames]
        return self._frames[scene]

    def load(self, scene: str, indices=None, *, load_depth: bool = True) -> Views:
        d = self._dir(scene)
        names = self.frames(scene)
        idx = self._pick(len(names), indices, f"dl3dv/{scene}")
        folder = self._folder(d)
        files = [d / folder / names[i] for i in idx]
        v = load_nerfstudio_views(d / "transforms.json", files, image_folder=folder, load_depth=False)
        order = {n: k for k, n in enumerate(v.names)}
        v = v.select([order[names[i]] for i in idx])
        v.meta.update({"dataset": self.name, "scene": scene, "image_folder": folder})
        return v


def write_dl3dv_copy(
    views: Views,
    root: str | Path,
    scene: str = "0a1b2c3d4e5f",
    *,
    downscale: int = 4,
    dist: dict[str, float] | None = None,
    benchmark_layout: bool = False,
) -> Path:
    """Write ``views`` as a DL3DV scene: images in images_<downscale>/, transforms.json with
    intrinsics for the ``downscale``-times larger original resolution (OPENCV model)."""
    d = Path(root) / scene / ("nerfstudio" if benchmark_layout else "")
    names = [f"frame_{i + 1:05d}.png" for i in range(len(views))]
    for i, n in enumerate(names):
        save_image(d / f"images_{downscale}" / n, views.images[i])
    full = views.cameras.resize(views.height * downscale, views.width * downscale)
    dist = dist if dist is not None else {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    write_transforms(
        d / "transforms.json", full, [f"images/{n}" for n in names], camera_model="OPENCV", dist=dist
    )
    return Path(root) / scene
