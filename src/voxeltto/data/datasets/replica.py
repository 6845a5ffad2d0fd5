"""Replica as preprocessed by NICE-SLAM (Zhu et al., CVPR 2022; https://github.com/cvg/nice-slam).

Layout (``bash scripts/download_replica.sh``)::

    <root>/cam_params.json                 {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}
                                           (1200x680, f 600, c (599.5, 339.5), scale 6553.5)
    <root>/<scene>/results/frame000000.jpg
    <root>/<scene>/results/depth000000.png  uint16, metres * scale (6553.5)
    <root>/<scene>/traj.txt                one row per frame: 16 numbers, camera-to-world
                                           row-major, OpenCV axes

NICE-SLAM puts pixel centres at integer coordinates (cx = (W - 1) / 2), so the principal point
moves by +0.5 into our convention; the writer undoes it. Without cam_params.json the NICE-SLAM
config values above are used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from voxeltto.core.errors import InputError
from voxeltto.io.images import load_depth_png, load_image, save_depth_png, save_image

from ..inputs import assemble_views
from ..views import Views
from ._common import check_pose, read_json, to_np, write_json
from .base import SceneDataset, register_dataset

__all__ = ["Replica", "write_replica_copy", "REPLICA_CAMERA"]

REPLICA_CAMERA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}


@register_dataset
class Replica(SceneDataset):
    name = "replica"
    frame_gap = (10, 80)
    has_depth = True

    def __init__(self, root) -> None:
        super().__init__(root)
        cp = self.root / "cam_params.json"
        cam = dict(REPLICA_CAMERA)
        if cp.is_file():
            data = read_json(cp)
            if not isinstance(data, dict) or not isinstance(data.get("camera"), dict):
                raise InputError(f"{cp}: needs a 'camera' object")
            for k in cam:
                if k in data["camera"]:
                    v = data["camera"][k]
                    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v <= 0:
                        raise InputError(f"{cp}: camera '{k}' must be a positive number, got {v!r}")
                    cam[k] = float(v)
        self.camera = cam

    def scenes(self) -> list[str]:
        return sorted(
            p.name for p in self.root.iterdir() if (p / "results").is_dir() and (p / "traj.txt").is_file()
        )

    def frames(self, scene: str) -> list[str]:
        self._check_scene(scene)
        return sorted(p.stem[len("frame") :] for p in (self.root / scene / "results").glob("frame*.jpg"))

    def _traj(self, scene: str) -> np.ndarray:
        path = self.root / scene / "traj.txt"
        rows = []
        for ln, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if not line.strip():
                continue
            try:
                v = [float(x) for x in line.split()]
            except ValueError as e:
                raise InputError(f"{path}:{ln}: non-numeric value") from e
            if len(v) != 16:
                raise InputError(f"{path}:{ln}: expected 16 numbers (a 4x4 row-major pose), got {len(v)}")
            rows.append(check_pose(np.array(v).reshape(4, 4), f"{path}:{ln}"))
        return np.stack(rows) if rows else np.zeros((0, 4, 4))

    def load(self, scene: str, indices=None, *, load_depth: bool = True) -> Views:
        ids = self.frames(scene)
        idx = self._pick(len(ids), indices, f"replica/{scene}")
        c2w = self._traj(scene)
        c = self.camera
        K0 = np.array([[c["fx"], 0, c["cx"] + 0.5], [0, c["fy"], c["cy"] + 0.5], [0, 0, 1.0]])
        res = self.root / scene / "results"
        imgs, Ks, w2cs, depths = [], [], [], []
        for i in idx:
            n = int(ids[i])
            if n >= len(c2w):
                raise InputError(f"replica/{scene}: traj.txt has {len(c2w)} poses, frame {ids[i]} has none")
            img = load_image(res / f"frame{ids[i]}.jpg")
            h, w = img.shape[-2:]
            if (w, h) != (int(c["w"]), int(c["h"])):
                raise InputError(
                    f"replica/{scene}: frame{ids[i]}.jpg is {w}x{h}, cam_params say {c['w']}x{c['h']}"
                )
            imgs.append(img)
            Ks.append(torch.from_numpy(K0))
            w2cs.append(torch.from_numpy(np.linalg.inv(c2w[n])))
            if load_depth:
                depths.append(load_depth_png(res / f"depth{ids[i]}.png", c["scale"]))
        meta = {"dataset": self.name, "scene": scene, "depth_scale": c["scale"]}
        return assemble_views(
            imgs, Ks, w2cs, [f"frame{ids[i]}" for i in idx], depths=depths if load_depth else None, meta=meta
        )


def write_replica_copy(
    views: Views, root: str | Path, scene: str = "room0", *, scale: float = 6553.5
) -> Path:
    """Write ``views`` in the NICE-SLAM Replica layout (cam_params.json from the first view's K)."""
    root = Path(root)
    K = to_np(views.cameras.K[0])
    write_json(
        root / "cam_params.json",
        {
            "camera": {
                "w": views.width,
                "h": views.height,
                "fx": K[0, 0],
                "fy": K[1, 1],
                "cx": K[0, 2] - 0.5,
                "cy": K[1, 2] - 0.5,
                "scale": scale,
            }
        },
    )
    res = root / scene / "results"
    for i in range(len(views)):
        save_image(res / f"frame{i:06d}.jpg", views.images[i], quality=95)
        if views.depths is not None:
            save_depth_png(res / f"depth{i:06d}.png", views.depths[i], scale)
    c2w = to_np(views.cameras.c2w)
    (root / scene / "traj.txt").write_text(
        "\n".join(" ".join(repr(float(x)) for x in m.reshape(-1)) for m in c2w) + "\n"
    )
    return root / scene
