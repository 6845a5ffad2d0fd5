"""ARKitScenes (Baruch et al., NeurIPS 2021 D&B; https://github.com/apple/ARKitScenes), low-res stream.

Layout (3DOD / raw downloads; the ``<video_id>_frames`` level exists in 3DOD only)::

    <root>/<Training|Validation>/<video_id>/[<video_id>_frames/]lowres_wide/<video_id>_<ts>.png
    .../lowres_depth/<video_id>_<ts>.png                  uint16 millimetres, same 256x192 grid
    .../lowres_wide_intrinsics/<video_id>_<ts>.pincam      one line: w h fx fy cx cy
    .../lowres_wide.traj                                   per line: ts  rx ry rz  tx ty tz

The .traj rotation is an angle-axis (Rodrigues) vector and, with the translation, maps world
to camera (the toolkit inverts it to get camera-to-world), so it is our w2c directly. Poses are
sampled at their own timestamps; each frame takes the nearest pose within ``max_dt`` seconds
(error otherwise). Scenes are ids "<split>/<video_id>".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from voxeltto.core.errors import InputError, InputNotFoundError
from voxeltto.io.images import load_depth_png, load_image, save_depth_png, save_image

from ..inputs import assemble_views
from ..views import Views
from ._common import rodrigues, rotation_log, to_np
from .base import SceneDataset, register_dataset

__all__ = ["ARKitScenes", "write_arkitscenes_copy", "read_traj", "read_pincam"]

DEPTH_SCALE = 1000.0


def read_traj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (T,), w2c (T, 4, 4)) of a .traj file."""
    if not path.is_file():
        raise InputNotFoundError(f"{path}: trajectory file not found")
    ts, mats = [], []
    for ln, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != 7:
            raise InputError(f"{path}:{ln}: expected 7 columns (ts rx ry rz tx ty tz), got {len(tok)}")
        try:
            v = np.array([float(t) for t in tok])
        except ValueError as e:
            raise InputError(f"{path}:{ln}: non-numeric value") from e
        if not np.isfinite(v).all():
            raise InputError(f"{path}:{ln}: non-finite value")
        M = np.eye(4)
        M[:3, :3] = rodrigues(v[1:4])
        M[:3, 3] = v[4:7]
        ts.append(v[0])
        mats.append(M)
    if not ts:
        raise InputError(f"{path}: empty trajectory")
    return np.array(ts), np.stack(mats)


def read_pincam(path: Path) -> tuple[int, int, np.ndarray]:
    """(width, height, K) of a .pincam file."""
    if not path.is_file():
        raise InputNotFoundError(f"{path}: intrinsics file not found")
    tok = path.read_text(encoding="utf-8", errors="replace").split()
    try:
        v = [float(t) for t in tok]
    except ValueError as e:
        raise InputError(f"{path}: non-numeric intrinsics") from e
    if len(v) != 6 or not np.isfinite(v).all() or min(v[:4]) <= 0:
        raise InputError(f"{path}: expected 'w h fx fy cx cy' with positive sizes and focals")
    w, h, fx, fy, cx, cy = v
    return int(w), int(h), np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


@register_dataset
class ARKitScenes(SceneDataset):
    name = "arkitscenes"
    frame_gap = (10, 60)  # ~10 fps low-res stream
    has_depth = True

    def __init__(self, root, max_dt: float = 0.02) -> None:
        super().__init__(root)
        self.max_dt = max_dt

    def scenes(self) -> list[str]:
        out = []
        for split in ("Training", "Validation"):
            d = self.root / split
            if d.is_dir():
                out += [
                    f"{split}/{p.name}"
                    for p in d.iterdir()
                    if self._frames_dir(p).joinpath("lowres_wide").is_dir()
                ]
        return sorted(out)

    @staticmethod
    def _frames_dir(scene_dir: Path) -> Path:
        sub = scene_dir / f"{scene_dir.name}_frames"
        return sub if sub.is_dir() else scene_dir

    def _fd(self, scene: str) -> Path:
        self._check_scene(scene)
        return self._frames_dir(self.root / scene)

    def frames(self, scene: str) -> list[str]:
        fd = self._fd(scene)
        stems = [p.stem for p in (fd / "lowres_wide").glob("*.png")]
        return sorted(stems, key=lambda s: _ts(s, fd))

    def load(self, scene: str, indices=None, *, load_depth: bool = True) -> Views:
        fd = self._fd(scene)
        stems = self.frames(scene)
        idx = self._pick(len(stems), indices, f"arkitscenes/{scene}")
        ts, w2c = read_traj(fd / "lowres_wide.traj")
        imgs, Ks, w2cs, depths = [], [], [], []
        for i in idx:
            s = stems[i]
            t = _ts(s, fd)
            j = int(np.argmin(np.abs(ts - t)))
            if abs(ts[j] - t) > self.max_dt:
                raise InputError(f"arkitscenes/{scene}: no pose within {self.max_dt}s of frame {s}")
            img = load_image(fd / "lowres_wide" / f"{s}.png")
            w, h, K = read_pincam(fd / "lowres_wide_intrinsics" / f"{s}.pincam")
            if (h, w) != tuple(img.shape[-2:]):
                raise InputError(
                    f"arkitscenes/{scene}: {s}.pincam says {w}x{h}, image is {img.shape[-1]}x{img.shape[-2]}"
                )
            imgs.append(img)
            Ks.append(torch.from_numpy(K))
            w2cs.append(torch.from_numpy(w2c[j]))
            if load_depth:
                d = load_depth_png(fd / "lowres_depth" / f"{s}.png", DEPTH_SCALE)
                if tuple(d.shape) != (h, w):
                    raise InputError(
                        f"arkitscenes/{scene}: depth {s}.png is {tuple(d.shape)}, image {(h, w)}"
                    )
                depths.append(d)
        meta = {"dataset": self.name, "scene": scene, "depth_scale": DEPTH_SCALE}
        return assemble_views(
            imgs, Ks, w2cs, stems_at(stems, idx), depths=depths if load_depth else None, meta=meta
        )


def stems_at(stems, idx):
    return [stems[i] for i in idx]


def _ts(stem: str, where: Path) -> float:
    try:
        return float(stem.rsplit("_", 1)[1])
    except (IndexError, ValueError) as e:
        raise InputError(f"{where}: frame name {stem!r} is not <video_id>_<timestamp>") from e


def write_arkitscenes_copy(
    views: Views,
    root: str | Path,
    video_id: str = "41069025",
    split: str = "Training",
    *,
    three_dod: bool = True,
) -> Path:
    """Write ``views`` as an ARKitScenes video (10 fps timestamps, 60 Hz-like pose offsets)."""
    sd = Path(root) / split / video_id
    fd = sd / f"{video_id}_frames" if three_dod else sd
    w2c, K = to_np(views.cameras.w2c), to_np(views.cameras.K)
    lines = []
    for i in range(len(views)):
        t = 6845.0 + 0.1 * i
        stem = f"{video_id}_{t:.3f}"
        save_image(fd / "lowres_wide" / f"{stem}.png", views.images[i])
        if views.depths is not None:
            save_depth_png(fd / "lowres_depth" / f"{stem}.png", views.depths[i], DEPTH_SCALE)
        k = K[i]
        (fd / "lowres_wide_intrinsics").mkdir(parents=True, exist_ok=True)
        (fd / "lowres_wide_intrinsics" / f"{stem}.pincam").write_text(
            " ".join(
                [str(views.width), str(views.height)]
                + [repr(float(x)) for x in (k[0, 0], k[1, 1], k[0, 2], k[1, 2])]
            )
            + "\n"
        )
        r = rotation_log(w2c[i, :3, :3])
        # the trajectory's clock is offset from the frame names by a few ms, as in the real data
        lines.append(" ".join(repr(float(x)) for x in [t + 0.004, *r, *w2c[i, :3, 3]]))
    (fd / "lowres_wide.traj").write_text("\n".join(lines) + "\n")
    return sd
