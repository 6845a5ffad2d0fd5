"""Validation of rigid pose matrices read from files (one rule for every reader)."""

from __future__ import annotations

from typing import Any

import numpy as np

from voxeltto.core.errors import InputError

__all__ = ["rigid_pose_4x4"]


def rigid_pose_4x4(value: Any, where: str, what: str = "pose") -> np.ndarray:
    """``value`` as a finite rigid 4x4 float64 matrix (a 3x4 one is padded), else ``ValueError``.

    where: file (and entry) named in the message; what: the field's name there. A proper rotation
    is required (orthonormal to 1e-3, det > 0): scaled, sheared or mirrored matrices are refused.
    """
    try:
        a = np.array(value, dtype=np.float64)
    except (ValueError, TypeError) as e:
        raise InputError(f"{where}: {what} is not a numeric matrix") from e
    if a.shape not in ((4, 4), (3, 4)):
        raise InputError(f"{where}: {what} must be 4x4 or 3x4, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{where}: {what} has non-finite entries")
    full = np.eye(4)
    full[: a.shape[0]] = a
    R = full[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise InputError(f"{where}: {what} rotation is not a proper rotation (scaled, sheared or mirrored)")
    return full
