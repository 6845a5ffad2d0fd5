"""The options of :func:`voxeltto.pipeline.reconstruct` (``voxeltto reconstruct`` has one flag per
field)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from voxeltto.core.config import Config
from voxeltto.core.errors import ConfigError
from voxeltto.refine import RefineConfig
from voxeltto.render import RenderMode

from .backend import Route
from .windows import plan_windows

PAPER_MEDIAN_BISECT = 12  # the median's bisection steps on the posed paper route (the paper gives no count)

__all__ = ["ReconstructOptions", "check_device"]


@dataclass
class ReconstructOptions(Config):
    """How :func:`reconstruct` runs; ``voxeltto reconstruct`` has one flag per field (``--tto-steps``
    for ``tto_steps``; ``tests/test_layers.py`` holds the two to the same defaults and choices).
    Invalid values raise :class:`~voxeltto.core.errors.ConfigError` naming the field."""

    preset: str | None = None
    """Model preset (``voxeltto info``); None: the default preset, ``tiny`` (the bundled demo weights)."""
    weights: str | None = None
    """Model weights (:mod:`voxeltto.build`): a .safetensors of the whole model (vfm.* + head.*) or of
    the head (a training checkpoint), a DA3 checkpoint folder or hub id ``hf:OWNER/NAME`` (VFM only), or
    ``random`` (untrained); None: the preset's bundled weights."""
    tto_steps: int = 20
    """TTO iterations when cameras are given (0: alignment only)."""
    renderer: RenderMode = "V"
    """Renderer of the input-view re-renders: V (stochastic-solid volume rendering) or R (3DGS
    rasterization)."""
    max_views: int | None = None
    """Use at most this many views, evenly spaced (None: all)."""
    device: str = "cpu"
    """``cpu`` or ``cuda[:N]``."""
    progress: bool = True
    """Progress lines and bars on stderr."""
    depth_refine: bool | None = None
    """With cameras: refine the depth photometrically against the given cameras after TTO
    (:mod:`voxeltto.tto.refine`; assumes constant brightness across views); None: the preset's choice
    (on for tiny, off for the DA3 presets)."""
    window: int | None = None
    """Views per VFM pass: more views run in windows fused into one voxel grid
    (:mod:`voxeltto.pipeline.windows`); None: windows of 32 when there are more than 32 views; 0:
    never (one pass over all views, memory quadratic in them)."""
    overlap: int = 8
    """Views shared by consecutive windows, 1..window-1 (their overlap places each window in the first
    one's frame)."""
    out_of_core: bool = False
    """Windowed runs: keep the per-view depth and confidence, the fused voxel grid and the decoded
    scene on disk while they are made (a temporary folder in TMPDIR, removed at the end), so memory
    holds a window and one grid bucket, not the whole grid (BENCHMARKS.md, long sequences: a
    bucket's share still grows with the views that see it); the scene is then read back for the
    outputs. The Gaussians come out in tile order."""
    route: Route = "default"
    """Posed route: ``default`` (the preset's TTO settings), ``paper`` (the paper's TTO and lift,
    ``voxeltto.tto.config.PAPER_CHOICES``; docs/paper_fidelity.md) or ``camera_enc`` (no TTO: the VFM
    conditioned on the given cameras through DA3's camera encoder, the paper's "Camera Enc." row;
    one pass, no windows). Unposed runs are the same under every route."""
    median_bisect: int | None = None
    """V's median depth in the depth renders: that many fixed bisection steps and one interpolation
    (the paper's § Stochastic Solid Volume Rendering: "a fixed number of bisection iterations"; the count is
    not stated there); 0: Newton-bisection to convergence; None: the route's (posed ``--route paper``:
    PAPER_MEDIAN_BISECT = 12, otherwise 0)."""
    holdout: int = 0
    """With cameras: hold out this many views (evenly spaced); they take no part in the
    reconstruction and are scored at the end (summary.json metrics "test views", and the
    refinement's curve)."""
    refine: int = 0
    """Refinement steps after the feed-forward pass (:mod:`voxeltto.refine`; 0: none): the scene
    optimised against the input views at their given size (:mod:`voxeltto.pipeline.refinement`; see
    ``voxeltto refine --help``)."""
    refine_mode: RenderMode = "V"
    """Renderer the refinement optimises through (V or R)."""
    refine_config: str | None = None
    """A YAML file of :class:`~voxeltto.refine.RefineConfig` fields (``--refine`` and ``--refine-mode``
    set its steps and renderer)."""
    keep_partial: bool = False
    """On Ctrl-C during the refinement, keep (and write) the scene refined so far."""

    def validate(self) -> ReconstructOptions:
        """``self`` when every field is valid, else :class:`ConfigError` naming the field."""
        # the types and choices of every field
        type(self).from_dict({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        if self.tto_steps < 0:
            raise ConfigError(f"tto_steps must be >= 0, got {self.tto_steps}", param="tto_steps")
        if self.max_views is not None and self.max_views < 1:
            raise ConfigError(f"max_views must be >= 1, got {self.max_views}", param="max_views")
        check_device(self.device)
        if self.window is not None and self.window != 0:
            plan_windows(self.window + 1, self.window, self.overlap)  # window >= 2, 1 <= overlap < window
        for name in ("holdout", "refine", "median_bisect"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}", param=name)
        self.refine_settings()  # the file reads and its fields check now, before any work
        return self

    def median_steps(self, posed: bool) -> int:
        """``median_bisect`` resolved for a posed or unposed run (the field's doc)."""
        if self.median_bisect is not None:
            return int(self.median_bisect)
        return PAPER_MEDIAN_BISECT if posed and self.route == "paper" else 0

    def refine_settings(self) -> RefineConfig:
        """The refinement's config: ``refine_config``'s file (or the defaults) with ``refine`` steps
        and ``refine_mode``."""
        base = RefineConfig() if self.refine_config is None else RefineConfig.load(self.refine_config)
        return base.replace(steps=self.refine, render_mode=self.refine_mode).validate()


def check_device(device: str) -> None:
    """Refuse a device string torch cannot run here (:class:`ConfigError`)."""
    if device != "cpu" and not device.startswith("cuda"):
        raise ConfigError(f"device must be cpu or cuda[:N], got {device!r}", param="device")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} was asked for but torch sees no CUDA device here; use cpu (or "
                          "install a CUDA build of torch, see README.md)", param="device")
