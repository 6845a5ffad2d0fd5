"""The reconstruction API: views in, a :class:`Reconstruction` out, written as a scene folder.

    from voxeltto.data import load_input
    from voxeltto.pipeline import ReconstructOptions, reconstruct, write_reconstruction

    rec = reconstruct(load_input("photos/", "photos/transforms.json"), ReconstructOptions(preset="tiny"))
    write_reconstruction(rec, "out/")

Modules: :mod:`.run` (options, :func:`reconstruct`), :mod:`.scene` (:class:`Reconstruction`,
:func:`render_views`, :func:`evaluate_views`), :mod:`.refinement` (refinement as a step of a
reconstruction), :mod:`.backend` (the :class:`Backend` protocol and the real model behind it),
:mod:`.outputs` (the scene folder: write and read). The model and its weights are built in
:mod:`voxeltto.build`.
"""

from .backend import Backend, Prediction, VoxelTTOBackend, load_backend
from .options import ReconstructOptions, check_device
from .outputs import check_scene_dir, load_scene, unique_stems, view_stem, write_outputs, write_reconstruction
from .run import check_intrinsics, reconstruct, select_views
from .scene import Reconstruction, evaluate_views, render_views
from .sizing import fit_size, fit_views

__all__ = [
    "Backend", "Prediction", "ReconstructOptions", "Reconstruction", "VoxelTTOBackend",
    "check_device", "check_intrinsics", "check_scene_dir", "evaluate_views", "fit_size", "fit_views",
    "load_backend", "load_scene", "reconstruct", "render_views", "select_views", "unique_stems", "view_stem",
    "write_outputs", "write_reconstruction",
]
