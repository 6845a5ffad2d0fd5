"""Data: posed views, procedural scenes, dataset readers, generic inputs and clip sampling."""

from .procedural import make_scene, make_trajectory, procedural_views, render_views
from .views import Views

__all__ = ["Views", "make_scene", "make_trajectory", "procedural_views", "render_views"]
