"""A held-out evaluation set of path-traced scenes (Mitsuba 3), never used for training.

Three scene kinds, each drawn from a seeded numpy RNG (a different distribution from the training
generator :mod:`voxeltto.data.procedural`: other textures, other layouts, global illumination):

* ``room``: a closed box room (textured floor, walls, ceiling), a ceiling area light and sometimes a
  window-like area light, furniture (tables, cabinets, sofas, stools, balls, rugs, paintings) with
  diffuse, plastic and rough-conductor materials; the camera sweeps an arc inside the room, looking
  at its middle.
* ``object``: a few objects on a textured ground with a mat, lit by a constant environment and an
  area light; the camera orbits them.
* ``outdoor``: a street between box buildings (facade textures), trees, lamp posts and cylinders,
  under a gradient sky (an importance-sampled ``envmap`` built here: blue zenith, pale horizon, a
  glow around the sun) and a ``directional`` sun; the camera walks down the street. (Mitsuba's
  ``sunsky`` works in 3.9.1, with its own z-up frame, but was ~3.5 dB noisier at equal spp.)

Path tracing: ``path`` integrator, max depth 5, rough coatings and conductors only (a smooth
coating makes caustic paths that next-event estimation cannot reach: fireflies), ``multijitter``
sampler (+2.5 to 7 dB over ``independent`` at equal spp), box pixel filter, one render thread
(``drjit.set_thread_count``). The RGB spp per kind (:data:`DEFAULT_SPP`) fit the whole default set
in about 24 minutes on one core; each scene's noise floor (PSNR between two renders of view 1
with different seeds) is measured and stored.

Per scene ``<kind>_<k>`` under ``--out``: ``views.safetensors`` (a :class:`voxeltto.data.views.Views`
with all views, depths and meta; even views are the inputs, odd ones the held-out test views),
``images/frame_XXXXX.png`` and ``cameras.json`` for the input views only
(``voxeltto reconstruct --images <scene>/images --cameras <scene>/cameras.json --out ...``), and
``index.json`` beside the scenes.

Conventions (verified numerically by ``tests/test_pathtraced.py`` and by :func:`self_check`):
OpenCV cameras (x right, y down, z forward), world-to-camera ``w2c``, pixel ``K`` with pixel centres
at +0.5; Mitsuba's camera frame is OpenCV's turned 180 degrees about z (x left, y up, z forward), so
``to_world = inv(w2c) @ diag(-1, -1, 1, 1)``; Mitsuba's ``principal_point_offset_x/y`` is
``-(cx - W/2) / W`` and ``-(cy - H/2) / H``; ``fov`` is the horizontal angle
``2 atan(W / (2 fx))`` (square pixels). Colours: linear radiance times a per-scene exposure, clipped to
[0, 1] and encoded with the sRGB curve (IEC 61966-2-1, what Mitsuba's ``Bitmap.convert(...,
srgb_gamma=True)`` does). Depth: Mitsuba's ``aov`` ``depth`` is the ray distance measured from the
camera's near-clip point, rendered with one sample at each pixel centre (``stratified`` sampler
without jitter, ``box`` filter), converted here to camera z (metres, 0 = no surface, the sky).

    .venv/bin/python scripts/make_pathtraced.py --out data/pathtraced --per-kind 3

Modules: :mod:`.settings` (name, version, kinds, camera, budget), :mod:`.textures`, :mod:`.shapes`
(materials and shapes as Mitsuba dicts), :mod:`.scenes` (one spec per kind), :mod:`.cameras`,
:mod:`.glue` (Mitsuba: set-up, scene, sensors, renders), :mod:`.generate` (a scene written, the self
check, the command line). Needs the ``pathtraced`` extra (Mitsuba 3).
"""

from __future__ import annotations

from .cameras import look_at, make_cameras
from .generate import main, parse_spp, render_scene, self_check
from .glue import (
    choose_exposure,
    load_scene,
    make_sensor,
    render_depth,
    render_linear,
    scene_seed,
    setup_mitsuba,
    to_world_from_w2c,
)
from .scenes import make_scene_spec
from .settings import DEFAULT_SPP, FOCAL_FRACTION, GENERATOR, GENERATOR_VERSION, KINDS
from .textures import linear_to_srgb

__all__ = [
    "DEFAULT_SPP", "FOCAL_FRACTION", "GENERATOR", "GENERATOR_VERSION", "KINDS", "choose_exposure",
    "linear_to_srgb", "load_scene", "look_at", "main", "make_cameras", "make_scene_spec", "make_sensor",
    "parse_spp", "render_depth", "render_linear", "render_scene", "scene_seed", "self_check",
    "setup_mitsuba", "to_world_from_w2c",
]
