"""Infinigen (Raistrick et al., CVPR 2023; https://github.com/princeton-vl/infinigen) frames.

Layout (``docs/GroundTruthAnnotations.md``)::

    <root>/<scene_seed>/frames/Image/camera_0/Image_0_0_0048_0.png
    <root>/<scene_seed>/frames/Depth/camera_0/Depth_0_0_0048_0.npy      float32, 2H x 2W, metres
    <root>/<scene_seed>/frames/camview/camera_0/camview_0_0_0048_0.npz  K (3x3), T (4x4 c2w), HW

T maps camera to world with +x right, +y down, +z forward (OpenCV), so it is used as is; K
comes from Blender's pixel grid, whose pixel centres are at +0.5 like ours. The depth is
stored at twice the image resolution: each image pixel averages its 2x2 block, and blocks that
straddle a depth edge (spread > 1 % of depth) are marked invalid rather than blended.
Older releases name files ``Image_0048_00_00.png``; any suffix after the type prefix is matched.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import torch

from voxeltto.core.errors import InputError, InputNotFoundError
from voxeltto.io.images import load_image, natural_key, save_image

from ..inputs import assemble_views
from ..views import Views
from ._common import check_pose, load_npy, save_npy, to_np
from .base import SceneDataset, register_dataset

__all__ = ["Infinigen", "write_infinigen_copy"]


@register_dataset
class Infinigen(SceneDataset):
    name = "infinigen"
    frame_gap = (6, 40)
    has_depth = True

    def __init__(self, root, camera: str = "camera_0") -> None:
        super().__init__(root)
        self.camera = camera

    def scenes(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir() if (p / "frames" / "Image").is_dir())

    def _dir(self, scene: str, kind: str) -> Path:
        return self.root / scene / "frames" / kind / self.camera

    def frames(self, scene: str) -> list[str]:
        self._check_scene(scene)
        d = self._dir(scene, "Image")
        if not d.is_dir():
            raise InputNotFoundError(f"infinigen: {d} missing")
        suffixes = [p.stem[len("Image_") :] for p in d.glob("Image_*.png")]
        return sorted(suffixes, key=natural_key)

    def load(self, scene: str, indices=None, *, load_depth: bool = True) -> Views:
        sfx = self.frames(scene)
        idx = self._pick(len(sfx), indices, f"infinigen/{scene}")
        imgs, Ks, w2cs, depths = [], [], [], []
        for i in idx:
            s = sfx[i]
            img = load_image(self._dir(scene, "Image") / f"Image_{s}.png")
            cv = self._dir(scene, "camview") / f"camview_{s}.npz"
            if not cv.is_file():
                raise InputNotFoundError(f"infinigen: {cv} missing")
            try:
                with np.load(cv, allow_pickle=False) as z:
                    K, T = np.asarray(z["K"], np.float64), z["T"]
            except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
                raise InputError(f"{cv}: unreadable camview (needs K and T): {e}") from e
            if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise InputError(f"{cv}: K must be a valid 3x3 intrinsics matrix")
            c2w = check_pose(T, str(cv))
            imgs.append(img)
            Ks.append(torch.from_numpy(K))
            w2cs.append(torch.from_numpy(np.linalg.inv(c2w)))
            if load_depth:
                dp = self._dir(scene, "Depth") / f"Depth_{s}.npy"
                depths.append(_half_res_depth(load_npy(dp), img.shape[-2:], dp))
        meta = {"dataset": self.name, "scene": scene, "camera": self.camera}
        return assemble_views(
            imgs, Ks, w2cs, [sfx[i] for i in idx], depths=depths if load_depth else None, meta=meta
        )


def _half_res_depth(d: np.ndarray, hw, path: Path) -> torch.Tensor:
    h, w = hw
    d = np.asarray(d, dtype=np.float64)
    if d.shape == (h, w):
        out = d
    elif d.shape == (2 * h, 2 * w):
        blk = d.reshape(h, 2, w, 2).transpose(0, 2, 1, 3).reshape(h, w, 4)
        out = blk.mean(-1)
        spread = blk.max(-1) - blk.min(-1)
        out = np.where(spread <= 0.01 * np.abs(out), out, 0.0)
    else:
        raise InputError(f"{path}: depth is {d.shape}, expected {(2 * h, 2 * w)} (or {(h, w)})")
    out = np.where(np.isfinite(out) & (out > 0), out, 0.0)
    return torch.from_numpy(out.astype(np.float32))


def write_infinigen_copy(views: Views, root: str | Path, scene: str = "1a2b3c4d") -> Path:
    """Write ``views`` in Infinigen's frames/ layout (depth upsampled 2x by repetition)."""
    base = Path(root) / scene / "frames"
    K, c2w = to_np(views.cameras.K), to_np(views.cameras.c2w)
    for i in range(len(views)):
        s = f"0_0_{i + 1:04d}_0"
        save_image(base / "Image" / "camera_0" / f"Image_{s}.png", views.images[i])
        if views.depths is not None:
            d = views.depths[i].numpy().astype(np.float32)
            save_npy(base / "Depth" / "camera_0" / f"Depth_{s}.npy", d.repeat(2, 0).repeat(2, 1))
        path = base / "camview" / "camera_0" / f"camview_{s}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, K=K[i], T=c2w[i], HW=np.array([views.height, views.width]))
    return Path(root) / scene
