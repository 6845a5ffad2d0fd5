"""``summary.json`` of a reconstruction: one dataclass, written by :func:`run_summary`.

The fields are the file's keys in order; the optional blocks (None) are left out of the file.
Later steps add their own keys to the dict (the refinement's ``refine``, the CLI's ``inputs``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from voxeltto import __version__
from voxeltto.data.views import Views

from .routes import RouteResult

__all__ = ["METRICS_NOTE", "RunSummary", "run_summary"]

METRICS_NOTE = ("input views: the scene rendered with the output cameras (cameras.json) at the processed "
                "size, against the input images resized (and cropped) to it")


@dataclass
class RunSummary:
    """What a reconstruction did and scored (``summary.json``)."""

    voxeltto: str
    """The package version that wrote it."""
    backend: str
    options: dict[str, Any]
    """The :class:`~voxeltto.pipeline.ReconstructOptions`, ``progress`` left out."""
    frame: str
    """``user`` (posed: the given cameras' frame and units) or ``model`` (unposed)."""
    posed: bool
    route: str
    views: list[str]
    size: list[int]
    """The processed size [H, W]."""
    sizing: dict[str, Any]
    """How the images were brought to it (:func:`~voxeltto.pipeline.fit_size`)."""
    counts: dict[str, int]
    metrics: dict[str, Any]
    metrics_at: dict[str, Any]
    timings_s: dict[str, float]
    tto: dict[str, Any] | None = None
    camera_enc: dict[str, Any] | None = None
    windows: dict[str, Any] | None = None
    video: dict[str, Any] | None = None
    """The frames kept from a video, with their time stamps."""
    holdout: list[str] | None = None
    """The held-out views' names."""

    def to_dict(self) -> dict[str, Any]:
        items = ((f.name, getattr(self, f.name)) for f in dataclasses.fields(self))
        return {k: v for k, v in items if v is not None}


def run_summary(options: dict[str, Any], backend: str, views: Views, posed: bool, route: str,
                sizing: dict[str, Any], result: RouteResult, gaussians: int, metrics: dict[str, Any],
                timings: dict[str, float], holdout: Views | None) -> RunSummary:
    """The summary of a run on ``views`` (processed size) that ``result`` predicted."""
    video = None
    if "video" in views.meta:
        kept, v = set(views.names), views.meta["video"]
        video = {**v, "frames": [f for f in v["frames"] if f["name"] in kept]}
    return RunSummary(
        voxeltto=__version__, backend=backend, options=options, frame="user" if posed else "model",
        posed=posed, route=route, views=list(views.names), size=[views.height, views.width], sizing=sizing,
        counts={"views": len(views), "voxels": int(result.pred.voxels), "gaussians": gaussians},
        metrics={"input views": metrics},
        metrics_at={"size": [views.height, views.width], "note": METRICS_NOTE},
        timings_s=timings, tto=result.tto, camera_enc=result.camera_enc, windows=result.windows, video=video,
        holdout=None if holdout is None else list(holdout.names))
