"""Data: posed views, procedural scenes, dataset readers, generic inputs and clip sampling."""

from .inputs import load_colmap_views, load_image_folder, load_input, load_nerfstudio_views
from .procedural import Scene, make_scene, make_trajectory, procedural_views, render_views
from .sampling import (
    Clip,
    ClipDataset,
    ClipIterableDataset,
    ClipSampler,
    ClipSource,
    ProceduralDataset,
    SamplingConfig,
    collate_clips,
    sample_frame_indices,
    split_context_target,
)
from .views import Views

__all__ = [
    "Clip",
    "ClipDataset",
    "ClipIterableDataset",
    "ClipSampler",
    "ClipSource",
    "ProceduralDataset",
    "SamplingConfig",
    "Scene",
    "Views",
    "collate_clips",
    "load_colmap_views",
    "load_image_folder",
    "load_input",
    "load_nerfstudio_views",
    "make_scene",
    "make_trajectory",
    "procedural_views",
    "render_views",
    "sample_frame_indices",
    "split_context_target",
]
