"""The shared scene vocabulary: cameras, Gaussians, SH, geometry and configs."""

from .cameras import Cameras, intrinsics_matrix
from .config import Config, ConfigError, register_preset
from .gaussians import Gaussians, covariance_from_scale_rot
from .geometry import (
    RobustSim3Fit,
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
    robust_sim3,
    rotation_angle,
    rotation_angle_deg,
    rotmat_to_quat,
    umeyama,
    umeyama_ransac,
)
from .sh import eval_sh, rgb_to_sh, sh_to_rgb

__all__ = [
    "Cameras", "Config", "ConfigError", "Gaussians", "RobustSim3Fit", "Sim3", "affine_inverse",
    "backproject_depth", "camera_centers", "covariance_from_scale_rot", "eval_sh", "intrinsics_matrix",
    "make_w2c", "normalize_quat", "normalize_to_first_camera", "quat_to_rotmat", "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz", "register_preset", "rgb_to_sh", "robust_sim3", "rotation_angle",
    "rotation_angle_deg", "rotmat_to_quat", "sh_to_rgb", "umeyama", "umeyama_ransac",
]
