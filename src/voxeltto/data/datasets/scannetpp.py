"""ScanNet++ (Yeshwanth et al., ICCV 2023; https://kaldir.vc.in.tum.de/scannetpp), DSLR and iPhone.

Layout (as downloaded, after the toolkit's DSLR undistortion step)::

    <root>/data/<scene_id>/dslr/resized_undistorted_images/DSC00001.JPG   (or undistorted_images/)
    <root>/data/<scene_id>/dslr/nerfstudio/transforms_undistorted.json    PINHOLE, OpenGL c2w,
                                                                          "frames" + "test_frames"
    <root>/data/<scene_id>/dslr/render_depth/DSC00001.png                 optional, uint16 mm
                                                                          (toolkit's mesh render)
    <root>/data/<scene_id>/iphone/rgb/frame_000000.jpg
    <root>/data/<scene_id>/iphone/depth/frame_000000.png                  uint16 mm, 256x192
    <root>/data/<scene_id>/iphone/pose_intrinsic_imu.json                 {frame: {"intrinsic": 3x3,
                                                                          "aligned_pose": 4x4 c2w}}

nerfstudio intrinsics put pixel centres at +0.5 like ours. iPhone frames are returned at the
depth resolution (RGB downscaled, K scaled) so depth is per pixel; iPhone poses are read as
OpenCV camera-to-world (ScanNet++ stores them so; flagged here because it is not re-verified).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from voxeltto.core.errors import InputError
from voxeltto.io.images import load_depth_png, load_image, natural_key, save_depth_png, save_image
from voxeltto.io.nerfstudio import frames_to_cameras, parse_transforms, read_transforms, write_transforms

from ..inputs import assemble_views
from ..views import Views
from ._common import check_pose, read_json, to_np, write_json
from .base import SceneDataset, register_dataset

__all__ = ["ScanNetPP", "write_scannetpp_copy"]

DEPTH_SCALE = 1000.0  # uint16 millimetres
_IMAGE_DIRS = ("resized_undistorted_images", "undistorted_images")


@register_dataset
class ScanNetPP(SceneDataset):
    name = "scannetpp"
    frame_gap = (4, 24)  # DSLR frames are sparse (a few hundred per scene)
    has_depth = True

    def __init__(self, root, stream: str = "dslr", include_test: bool = True) -> None:
        super().__init__(root)
        if stream not in ("dslr", "iphone"):
            raise InputError(f"scannetpp: stream must be 'dslr' or 'iphone', got {stream!r}")
        self.stream = stream
        self.include_test = include_test
        self._cache: dict[str, list] = {}

    def scenes(self) -> list[str]:
        d = self.root / "data"
        if not d.is_dir():
            raise InputError(f"scannetpp: {self.root} has no data/ folder")
        sub = "dslr" if self.stream == "dslr" else "iphone"
        return sorted(p.name for p in d.iterdir() if (p / sub).is_dir())

    def _dslr(self, scene: str):
        if scene not in self._cache:
            base = self.root / "data" / scene / "dslr"
            tf = base / "nerfstudio" / "transforms_undistorted.json"
            frames, _ = read_transforms(tf)
            if self.include_test:
                data = read_json(tf)
                if data.get("test_frames"):
                    frames = frames + parse_transforms(data, tf.parent, str(tf), key="test_frames")[0]
            img_dir = next((base / d for d in _IMAGE_DIRS if (base / d).is_dir()), None)
            if img_dir is None:
                raise InputError(f"scannetpp: {base} has none of {_IMAGE_DIRS}")
            for f in frames:
                f.file_path = img_dir / Path(f.rel_path).name
            frames.sort(key=lambda f: natural_key(f.file_path.name))
            self._cache[scene] = frames
        return self._cache[scene]

    def _iphone(self, scene: str):
        if scene not in self._cache:
            base = self.root / "data" / scene / "iphone"
            meta = read_json(base / "pose_intrinsic_imu.json")
            if not isinstance(meta, dict) or not meta:
                raise InputError(f"scannetpp: {base / 'pose_intrinsic_imu.json'} holds no frames")
            self._cache[scene] = sorted(meta.items(), key=lambda kv: natural_key(kv[0]))
        return self._cache[scene]

    def frames(self, scene: str) -> list[str]:
        self._check_scene(scene)
        if self.stream == "dslr":
            return [f.file_path.name for f in self._dslr(scene)]
        return [k for k, _ in self._iphone(scene)]

    def load(self, scene: str, indices=None, *, load_depth: bool = True) -> Views:
        names = self.frames(scene)
        idx = self._pick(len(names), indices, f"scannetpp/{scene}")
        if self.stream == "dslr":
            return self._load_dslr(scene, idx, load_depth)
        return self._load_iphone(scene, idx, load_depth)

    def _load_dslr(self, scene, idx, load_depth) -> Views:
        frames = self._dslr(scene)
        base = self.root / "data" / scene / "dslr"
        imgs, Ks, w2cs, depths, names = [], [], [], [], []
        for i in idx:
            f = frames[i]
            img = load_image(f.file_path)
            h, w = img.shape[-2:]
            cam = frames_to_cameras([f], h, w)
            imgs.append(img)
            Ks.append(cam.K[0].double())
            w2cs.append(cam.w2c[0].double())
            dp = base / "render_depth" / (f.file_path.stem + ".png")
            depths.append(load_depth_png(dp, DEPTH_SCALE) if load_depth and dp.is_file() else None)
            names.append(f.file_path.name)
        has = all(d is not None for d in depths)
        meta = {"dataset": self.name, "scene": scene, "stream": "dslr", "depth_scale": DEPTH_SCALE}
        return assemble_views(imgs, Ks, w2cs, names, depths=depths if has else None, meta=meta)

    def _load_iphone(self, scene, idx, load_depth) -> Views:
        items = self._iphone(scene)
        base = self.root / "data" / scene / "iphone"
        imgs, Ks, w2cs, depths, names = [], [], [], [], []
        for i in idx:
            name, rec = items[i]
            where = f"{base / 'pose_intrinsic_imu.json'}[{name}]"
            if (
                not isinstance(rec, dict)
                or "intrinsic" not in rec
                or not ("aligned_pose" in rec or "pose" in rec)
            ):
                raise InputError(f"{where}: needs 'intrinsic' and 'aligned_pose'")
            K = np.asarray(rec["intrinsic"], dtype=np.float64)
            if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise InputError(f"{where}: 'intrinsic' must be a valid 3x3 matrix")
            c2w = check_pose(rec.get("aligned_pose", rec.get("pose")), where)
            img = load_image(base / "rgb" / f"{name}.jpg")
            dpath = base / "depth" / f"{name}.png"
            d = load_depth_png(dpath, DEPTH_SCALE) if load_depth else None
            h, w = img.shape[-2:]
            if d is not None and tuple(d.shape) != (h, w):
                dh, dw = d.shape
                img = torch.nn.functional.interpolate(
                    img[None], size=(dh, dw), mode="bilinear", antialias=True, align_corners=False
                )[0].clamp(0, 1)
                K = np.diag([dw / w, dh / h, 1.0]) @ K
            imgs.append(img)
            Ks.append(torch.from_numpy(K))
            w2cs.append(torch.from_numpy(np.linalg.inv(c2w)))
            depths.append(d)
            names.append(name)
        meta = {"dataset": self.name, "scene": scene, "stream": "iphone", "depth_scale": DEPTH_SCALE}
        return assemble_views(imgs, Ks, w2cs, names, depths=depths if load_depth else None, meta=meta)


def write_scannetpp_copy(
    views: Views, root: str | Path, scene: str = "0a5c013435", *, stream: str = "dslr", n_test: int = 1
) -> Path:
    """Write ``views`` as a ScanNet++ scene (DSLR: JPGs + transforms_undistorted.json with the
    last ``n_test`` frames under "test_frames", depth as render_depth PNGs; iPhone: rgb/depth/
    pose_intrinsic_imu.json). Returns the scene folder."""
    base = Path(root) / "data" / scene
    if stream == "dslr":
        d = base / "dslr"
        names = [f"DSC{i + 1:05d}.JPG" for i in range(len(views))]
        for i, n in enumerate(names):
            save_image(d / "resized_undistorted_images" / n, views.images[i], quality=95)
            if views.depths is not None:
                save_depth_png(d / "render_depth" / f"DSC{i + 1:05d}.png", views.depths[i], DEPTH_SCALE)
        tf = d / "nerfstudio" / "transforms_undistorted.json"
        write_transforms(tf, views.cameras, names, camera_model="PINHOLE")
        data = read_json(tf)
        k = len(data["frames"]) - n_test
        data["frames"], data["test_frames"] = data["frames"][:k], data["frames"][k:]
        write_json(tf, data)
        return base
    if stream != "iphone":
        raise InputError(f"stream must be 'dslr' or 'iphone', got {stream!r}")
    d = base / "iphone"
    meta = {}
    c2w = to_np(views.cameras.c2w)
    K = to_np(views.cameras.K)
    for i in range(len(views)):
        n = f"frame_{i * 10:06d}"
        save_image(d / "rgb" / f"{n}.jpg", views.images[i], quality=95)
        if views.depths is not None:
            save_depth_png(d / "depth" / f"{n}.png", views.depths[i], DEPTH_SCALE)
        meta[n] = {
            "intrinsic": K[i].tolist(),
            "aligned_pose": c2w[i].tolist(),
            "pose": c2w[i].tolist(),
            "timestamp": i / 60.0,
        }
    write_json(d / "pose_intrinsic_imu.json", meta)
    return base
