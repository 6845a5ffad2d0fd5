"""How images of any size are brought to a model's input size, and cameras carried between the
two: :func:`fit_size` plans it (scale the longest side down, centre-crop to the patch grid, the
record that ``summary["sizing"]`` keeps), :func:`apply_sizing` does it to views,
:func:`input_size_cameras` / :func:`processed_size_cameras` move cameras back and forth."""

from __future__ import annotations

from typing import Any

from voxeltto.core import Cameras
from voxeltto.core.errors import InputError
from voxeltto.data.views import Views

from .backend import Backend

__all__ = ["apply_sizing", "fit_size", "fit_views", "input_size_cameras", "processed_size_cameras"]


def fit_size(height: int, width: int, long_side: int, patch: int = 14) -> dict[str, Any]:
    """How images of ``height`` x ``width`` are brought to a model that runs at ``long_side``.

    Larger images are scaled down (one factor for both axes) so their longest side is
    ``long_side``; smaller ones keep their size (no upscaling). Then each side is cropped, centred,
    down to a multiple of ``patch`` (at most ``patch - 1`` pixels). Images with a side below 2
    patches, before or after the scaling, are refused with :class:`InputError`.
    Returns {"input", "scaled", "size", "scale", "resized", "cropped", "note"}.
    """
    if min(height, width) < 2 * patch:
        raise InputError(f"the images are {height}x{width} pixels: too small, every side needs at least "
                         f"{2 * patch} pixels (2 patches of {patch}); use larger images")
    s = min(1.0, long_side / max(height, width))
    h1, w1 = (height, width) if s == 1.0 else (max(1, round(height * s)), max(1, round(width * s)))
    if min(h1, w1) < 2 * patch:
        raise InputError(f"the images are {height}x{width} pixels: scaled to the model's {long_side} px they "
                         f"would be {h1}x{w1}, a side below {2 * patch} pixels (2 patches); crop them to a "
                         "less extreme aspect ratio")
    h2, w2 = h1 // patch * patch, w1 // patch * patch
    notes = []
    if s < 1.0:
        notes.append(f"scaled {height}x{width} -> {h1}x{w1} (x{s:.4g}, aspect kept)")
    if (h2, w2) != (h1, w1):
        notes.append(f"centre-cropped {h1}x{w1} -> {h2}x{w2} (sides to multiples of the {patch} px patch)")
    note = (f"images {height}x{width}: " + ", then ".join(notes) + f"; the model runs at a longest side of "
            f"at most {long_side} px") if notes else f"images {height}x{width}: used as they are"
    return {"input": [height, width], "scaled": [h1, w1], "size": [h2, w2], "scale": s,
            "resized": s < 1.0, "cropped": (h2, w2) != (h1, w1), "long_side": long_side, "note": note}


def fit_views(views: Views, backend: Backend) -> tuple[Views, dict[str, Any]]:
    """``views`` at the backend's input size (:func:`fit_size` with its ``process_res`` and patch
    size; backends without them take the views as they are) and the record of what was done."""
    long_side, patch = backend.process_res, backend.patch_size
    if long_side is None or patch is None:
        return views, {"input": [views.height, views.width], "size": [views.height, views.width],
                       "resized": False, "cropped": False, "note": "used as given (backend without a size)"}
    plan = fit_size(views.height, views.width, int(long_side), int(patch))
    return apply_sizing(views, plan), plan


def _crop_offset(plan: dict[str, Any]) -> tuple[int, int]:
    """(top, left) of the centred crop from the scaled size to the processed size."""
    (h1, w1), (h2, w2) = plan.get("scaled", plan["input"]), plan["size"]
    return (h1 - h2) // 2, (w1 - w2) // 2


def apply_sizing(views: Views, plan: dict[str, Any]) -> Views:
    """``views`` (at ``plan["input"]``) scaled and cropped as ``plan`` (:func:`fit_size`) says."""
    (h1, w1), (h2, w2) = plan.get("scaled", plan["input"]), plan["size"]
    if (h1, w1) != (views.height, views.width):
        views = views.resize(h1, w1)
    if (h2, w2) != (h1, w1):
        views = views.crop(*_crop_offset(plan), h2, w2)
    return views


def input_size_cameras(cams: Cameras, sizing: dict[str, Any]) -> Cameras:
    """Cameras of the processed size (``sizing["size"]``) carried to the input size (``sizing["input"]``)."""
    (h0, w0), (h1, w1), (h2, w2) = sizing["input"], sizing.get("scaled", sizing["input"]), sizing["size"]
    if (cams.height, cams.width) != (h2, w2):
        raise InputError(f"the scene's cameras are {cams.height}x{cams.width}, its summary's processed size "
                         f"{h2}x{w2}: the folder was not written by this version of voxeltto reconstruct")
    top, left = _crop_offset(sizing)
    K = cams.K.clone()
    K[:, 0, 2] += left
    K[:, 1, 2] += top
    return Cameras(cams.w2c.clone(), K, h1, w1).resize(h0, w0)


def processed_size_cameras(cams: Cameras, sizing: dict[str, Any]) -> Cameras:
    """The inverse of :func:`input_size_cameras`."""
    (h1, w1), (h2, w2) = sizing.get("scaled", sizing["input"]), sizing["size"]
    return cams.resize(h1, w1).crop(*_crop_offset(sizing), h2, w2)
