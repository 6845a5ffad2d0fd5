"""The shared scene vocabulary: cameras, Gaussians, SH, geometry and configs."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# Loaded on first use (PEP 562): ``voxeltto.core.errors`` and ``voxeltto.core.interrupts`` are
# imported by the command line before torch, so that Ctrl-C is handled from the first moment.
_LAZY = {
    "Cameras": "cameras",
    "Config": "config",
    "ConfigError": "config",
    "Gaussians": "gaussians",
    "RobustSim3Fit": "sim3_fit",
    "RobustSim3Options": "sim3_fit",
    "Sim3": "geometry",
    "affine_inverse": "geometry",
    "backproject_depth": "geometry",
    "camera_centers": "geometry",
    "covariance_from_scale_rot": "gaussians",
    "eval_sh": "sh",
    "intrinsics_matrix": "cameras",
    "look_at_w2c": "cameras",
    "make_w2c": "geometry",
    "normalize_quat": "geometry",
    "normalize_to_first_camera": "geometry",
    "quat_to_rotmat": "geometry",
    "quat_wxyz_to_xyzw": "geometry",
    "quat_xyzw_to_wxyz": "geometry",
    "register_preset": "config",
    "rgb_to_sh": "sh",
    "robust_sim3": "sim3_fit",
    "rotation_angle": "geometry",
    "rotation_angle_deg": "geometry",
    "rotmat_to_quat": "geometry",
    "sh_to_rgb": "sh",
    "umeyama": "geometry",
    "umeyama_ransac": "geometry",
}

if TYPE_CHECKING:
    from .cameras import Cameras, intrinsics_matrix, look_at_w2c
    from .config import Config, ConfigError, register_preset
    from .gaussians import Gaussians, covariance_from_scale_rot
    from .geometry import (
        Sim3,
        affine_inverse,
        backproject_depth,
        camera_centers,
        make_w2c,
        normalize_quat,
        normalize_to_first_camera,
        quat_to_rotmat,
        quat_wxyz_to_xyzw,
        quat_xyzw_to_wxyz,
        rotation_angle,
        rotation_angle_deg,
        rotmat_to_quat,
        umeyama,
        umeyama_ransac,
    )
    from .sh import eval_sh, rgb_to_sh, sh_to_rgb
    from .sim3_fit import RobustSim3Fit, RobustSim3Options, robust_sim3

__all__ = [
    "Cameras", "Config", "ConfigError", "Gaussians", "RobustSim3Fit", "RobustSim3Options", "Sim3",
    "affine_inverse", "backproject_depth", "camera_centers", "covariance_from_scale_rot", "eval_sh",
    "intrinsics_matrix", "look_at_w2c", "make_w2c", "normalize_quat", "normalize_to_first_camera",
    "quat_to_rotmat", "quat_wxyz_to_xyzw", "quat_xyzw_to_wxyz", "register_preset", "rgb_to_sh",
    "robust_sim3", "rotation_angle", "rotation_angle_deg", "rotmat_to_quat", "sh_to_rgb", "umeyama",
    "umeyama_ransac",
]


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
