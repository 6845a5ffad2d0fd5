"""The COLMAP model in memory: cameras, images, points (:class:`ColmapModel`), the camera
models, and where a model folder is."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from voxeltto.core.errors import InputError

# name -> (COLMAP model id, number of parameters)
CAMERA_MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
    "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5),
    "THIN_PRISM_FISHEYE": (10, 12),
}
_MODEL_BY_ID = {v[0]: k for k, v in CAMERA_MODELS.items()}
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
UNDISTORTABLE = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


@dataclass
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # float64

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise InputError(f"unknown COLMAP camera model {self.model!r}")
        self.params = np.asarray(self.params, dtype=np.float64).reshape(-1)
        n = CAMERA_MODELS[self.model][1]
        if self.params.size != n:
            raise InputError(
                f"COLMAP camera {self.id}: model {self.model} takes {n} parameters, got {self.params.size}"
            )
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"COLMAP camera {self.id}: size {self.width}x{self.height} must be positive")
        if not np.isfinite(self.params).all():
            raise InputError(f"COLMAP camera {self.id}: non-finite parameters")


@dataclass
class ColmapImage:
    id: int
    qvec: np.ndarray  # (4,) w, x, y, z, world-to-camera
    tvec: np.ndarray  # (3,)
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))


@dataclass
class ColmapPoints:
    """Sparse points as arrays; tracks[i] is an (L, 2) int array of (image_id, point2D_idx)."""

    ids: np.ndarray  # (P,) int64
    xyz: np.ndarray  # (P, 3) float64
    rgb: np.ndarray  # (P, 3) uint8
    error: np.ndarray  # (P,) float64
    tracks: list[np.ndarray]

    @staticmethod
    def empty() -> ColmapPoints:
        return ColmapPoints(
            np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), []
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass
class ColmapModel:
    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: ColmapPoints = field(default_factory=ColmapPoints.empty)

    def validate(self, where: str = "COLMAP model") -> None:
        for im in self.images.values():
            if im.camera_id not in self.cameras:
                raise InputError(
                    f"{where}: image {im.id} ({im.name}) refers to missing camera {im.camera_id}"
                )
            if not (np.isfinite(im.qvec).all() and np.isfinite(im.tvec).all()):
                raise InputError(f"{where}: image {im.id} ({im.name}) has a non-finite pose")
            if np.linalg.norm(im.qvec) < 1e-8:
                raise InputError(f"{where}: image {im.id} ({im.name}) has a zero quaternion")


# --------------------------------------------------------------------------------------------
# locating a model
# --------------------------------------------------------------------------------------------
def find_model_dir(path: str | Path) -> Path:
    """The folder holding cameras/images(.bin|.txt): ``path`` itself, ``path/sparse/0``,
    ``path/sparse`` or ``path/0``."""
    path = Path(path)
    for cand in (path, path / "sparse" / "0", path / "sparse", path / "0", path / "colmap" / "sparse" / "0"):
        if any((cand / f"cameras{e}").is_file() for e in (".bin", ".txt")):
            return cand
    raise InputError(f"{path}: no COLMAP model found (looked for cameras.bin/.txt in it and in sparse/0)")
