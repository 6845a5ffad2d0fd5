"""Procedural scenes: analytic primitives, procedural textures, Lambertian shading, a ray caster.

The embedded default data for tests, the demo and small training runs. Everything is
deterministic by seed and vectorised in torch (one ray per pixel centre, all primitives tested
against all rays), so clips can be generated on the fly.

World frame: metres, +y up, ground/floor at y = 0. Cameras are OpenCV world-to-camera as
everywhere else. Depth is exact camera z of the first hit; sky pixels get depth 0 (invalid).
Shading (``style``): ``"flat"`` (default) is Lambertian (directional lights + one point light +
ambient, no shadows and no specular), so a surface point has the same colour in every view;
``"shaded"`` adds cast shadows (a shadow ray per light; rooms' walls do not block their
directional lights, which stand for light through windows), Blinn-Phong highlights of a
per-primitive strength and sharpness (view-dependent colour) and a per-view exposure gain in
[0.8, 1.25] (auto-exposure), the departures from constant brightness that photographs have.

    views = procedural_views(seed=0, n_views=8, height=224, width=448, kind="room")
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..views import Views
from .raycast import STYLES, render_rays, render_views
from .scenes import GENERATOR_VERSION, PRIMITIVE_KINDS, SCENE_KINDS, Primitive, Scene, make_scene
from .trajectories import TRAJECTORY_KINDS, make_trajectory

__all__ = [
    "GENERATOR_VERSION", "PRIMITIVE_KINDS", "SCENE_KINDS", "STYLES", "TRAJECTORY_KINDS", "Primitive", "Scene",
    "make_scene", "make_trajectory", "procedural_views", "render_rays", "render_views",
]


def procedural_views(
    seed: int = 0,
    n_views: int = 8,
    height: int = 224,
    width: int = 448,
    kind: str = "room",
    trajectory: str = "video",
    *,
    cache_dir: str | Path | None = None,
    device: str | torch.device | None = None,
    style: str = "flat",
) -> Views:
    """Scene ``make_scene(seed, kind)`` rendered along ``make_trajectory(..., trajectory)`` in
    ``style`` (module doc).

    With ``cache_dir`` the result is stored there (safetensors) and read back on the next call
    with the same arguments.
    """
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / (
            f"procedural_v{GENERATOR_VERSION}_{kind}_{trajectory}_s{seed}_n{n_views}_"
            f"{height}x{width}{'' if style == 'flat' else '_' + style}.safetensors"
        )
        if path.is_file():
            return Views.load(path).to(device)
    scene = make_scene(seed, kind)
    cams = make_trajectory(scene, n_views, trajectory, height, width, seed=seed)
    views = render_views(scene, cams, device=device, style=style)
    views.meta["trajectory"] = trajectory
    if path is not None:
        views.save(path)
    return views
