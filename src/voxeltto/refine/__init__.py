"""Refinement: per-scene optimisation of a scene's Gaussians against its input views.

    result = refine(scene, images, cameras, RefineConfig(steps=300))

:mod:`.loop` (the step), :mod:`.strategy` (densification and pruning), :mod:`.params` (the
parametrisation and the camera corrections), :mod:`.init` (3DGS's starts from points or a box).
"""

from .config import RefineConfig
from .init import gaussians_from_points, knn_rms_distance, random_points, recolor_from_views
from .loop import RefineResult, refine, scene_extent
from .params import CameraCorrection, rotvec_to_rotmat, to_gaussians, to_params
from .strategy import DensityStats, densify_and_prune, screen_grad_norm

__all__ = ["CameraCorrection", "DensityStats", "RefineConfig", "RefineResult", "densify_and_prune",
           "gaussians_from_points", "knn_rms_distance", "random_points", "recolor_from_views",
           "refine", "rotvec_to_rotmat",
           "scene_extent", "screen_grad_norm", "to_gaussians", "to_params"]
