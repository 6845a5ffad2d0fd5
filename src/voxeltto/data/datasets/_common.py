"""Small helpers shared by the readers and writers of dataset copies."""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from voxeltto.core.errors import InputError, InputNotFoundError
from voxeltto.core.geometry import rotmat_to_quat
from voxeltto.io.atomic import atomic_path
from voxeltto.io.jsonfile import read_json, write_json
from voxeltto.io.poses import rigid_pose_4x4

__all__ = ["read_json", "write_json", "save_npy", "load_npy", "check_pose", "rodrigues", "rotation_log"]


def save_npy(path: Path, a: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, a, allow_pickle=False)


def load_npy(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputNotFoundError(f"{path}: file not found")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise InputError(f"{path}: unreadable .npy ({e})") from e


def check_pose(M: np.ndarray, where: str) -> np.ndarray:
    """A finite rigid 4x4 (or 3x4, padded) matrix, else ValueError."""
    return rigid_pose_4x4(M, where, "pose")


def rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation matrix of an angle-axis vector (3,) (OpenCV's Rodrigues)."""
    r = np.asarray(r, dtype=np.float64)
    th = float(np.linalg.norm(r))
    if th < 1e-12:
        return np.eye(3)
    k = r / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * (Kx @ Kx)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Angle-axis vector (3,) of a rotation matrix (inverse of :func:`rodrigues`)."""

    q = rotmat_to_quat(torch.from_numpy(np.asarray(R, dtype=np.float64))).numpy()
    w, v = q[0], q[1:]
    s = float(np.linalg.norm(v))
    if s < 1e-15:
        return np.zeros(3)
    return v / s * 2.0 * math.atan2(s, w)


def to_np(x: Tensor) -> np.ndarray:
    return x.detach().double().cpu().numpy()
