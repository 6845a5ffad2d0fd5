"""The options of ``voxeltto eval`` (:class:`EvalOptions`) and what they build: the backend, the
model overrides of the protocol, the LPIPS network."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from voxeltto import pipeline
from voxeltto.core.config import Config
from voxeltto.core.errors import ConfigError, InputNotFoundError
from voxeltto.metrics.lpips import LPIPSWeightsMissing, load_lpips_vgg
from voxeltto.render import RenderMode

from .protocols import (
    PAPER_PROCESS_RES,
    EvalProtocol,
    ProtocolConfig,
    paper_overrides,
    parse_settings,
)
from .surface import SurfaceConfig

__all__ = ["METRIC_DATASETS", "EvalOptions", "effective_process_res", "load_lpips", "make_backend",
           "metric_voxels", "model_overrides_for"]

# datasets whose given cameras are in metres (their depth tables print cm, DEPTH_UNITS)
METRIC_DATASETS = ("replica", "scannetpp", "arkitscenes", "infinigen")


@dataclass
class EvalOptions(Config):
    """How :func:`run_eval` runs; ``voxeltto eval`` has one flag per field (``tests/test_layers.py``
    holds the two to the same defaults and choices). Invalid values raise :class:`ConfigError`
    naming the field."""

    dataset: str
    """The dataset reader (:data:`voxeltto.data.datasets.DATASETS`)."""
    root: str
    """The dataset root, as distributed."""
    scenes: list[str] | None = None
    """Scenes to evaluate (None: every scene of the dataset)."""
    preset: str | None = None
    """Model preset (``voxeltto info``); None: the default preset."""
    weights: str | None = None
    """Model weights, a spec of :mod:`voxeltto.build` (as reconstruct's; ``random``: untrained,
    smoke tests only)."""
    model_overrides: list[str] = field(default_factory=list)
    """Dotted model config overrides, e.g. ``head.decoder.gaussians_per_voxel=1``."""
    settings: str = "no-tto,tto"
    """Comma-separated settings: no-tto, camera-enc (the VFM conditioned on the context cameras, no
    TTO), tto, tto@N, refine@N (TTO, then N steps of :mod:`voxeltto.refine` against the context
    views); ``protocol="paper"`` on DTU adds camera-enc."""
    tto_steps: int = 20
    """TTO iterations of the ``tto`` setting."""
    renderer: RenderMode = "V"
    """Renderer at evaluation."""
    depth_scale: Literal["umeyama", "median"] = "umeyama"
    """The no-TTO depth scale policy (after TTO depth is compared unscaled)."""
    n_context: int | None = None
    """Context views per scene (None: the dataset's frame selection)."""
    n_test: int | None = None
    """Test views per scene (None: the dataset's frame selection)."""
    window: int | None = None
    """Frame window of the context (video datasets)."""
    seed: int = 0
    """Frame-selection seed."""
    max_depth: float | None = None
    """Ground-truth depth beyond this is ignored."""
    device: str = "cpu"
    """``cpu`` or ``cuda[:N]``."""
    lpips: bool = True
    """Compute LPIPS."""
    lpips_weights: str | None = None
    """LPIPS-VGG weights, one file with the VGG16 trunk and the v0.1 heads; None: the usual lookup."""
    sweep: list[int] | None = None
    """Also sweep these TTO iterations (test-view LPIPS and AbsRel against iterations)."""
    figures: bool = True
    """Write PNG figures (matplotlib)."""
    method: str = "VoxelTTO"
    """Row label in the tables."""
    progress: bool = True
    """Progress bars on stderr."""
    dataset_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the dataset reader."""
    dtu_eval_root: str | None = None
    """DTU only: the official evaluation data ("MVS Data" with ObsMask/ and Points/stl/) for the
    Chamfer surface metric; None: looked up in ``root`` and its parent."""
    surface: dict[str, Any] = field(default_factory=dict)
    """:class:`~voxeltto.eval.surface.SurfaceConfig` fields."""
    protocol: EvalProtocol = "default"
    """``default`` (ours) or ``paper``: the paper's route and tables. Under ``paper`` the model's TTO
    config gets :data:`voxeltto.tto.config.PAPER_CHOICES` (model overrides, before
    ``model_overrides``), every pose row (w/o TTO and TTO) uses the paper's first-camera alignment,
    the no-TTO setting is the "w/o TTO" row (the frozen VFM's prediction, also the sweep's 0), the
    depth-loss ablation drops the L1 and the alignment terms, and ``process_res`` defaults to 518."""
    process_res: int | None = None
    """Longest image side the model runs at, in pixels (a multiple of the patch size; smaller images
    are not upscaled); None: the preset's (504 for the DA3 presets, 84 for ``tiny``), or 518 under
    ``protocol="paper"``. The runtime chart is measured at this size."""

    def validate(self) -> EvalOptions:
        """``self`` when every field is valid, else :class:`ConfigError` / :class:`InputError`."""
        type(self).from_dict({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})  # types
        parse_settings(self.settings, self.tto_steps, self.protocol)
        ProtocolConfig(renderer=self.renderer, depth_scale=self.depth_scale)
        if self.process_res is not None and self.process_res < 28:
            raise ConfigError(f"process_res must be >= 28 px (2 patches), got {self.process_res}",
                              param="process_res")
        if self.tto_steps < 0:
            raise ConfigError(f"tto_steps must be >= 0, got {self.tto_steps}", param="tto_steps")
        if self.sweep is not None and (not self.sweep or any(int(k) < 0 for k in self.sweep)):
            raise ConfigError(f"sweep needs TTO iteration counts >= 0, got {self.sweep}", param="sweep")
        pipeline.check_device(self.device)
        if not Path(self.root).is_dir():
            raise InputNotFoundError(f"dataset root {self.root} is not a folder", param="root")
        if self.dtu_eval_root is not None and not Path(self.dtu_eval_root).is_dir():
            raise InputNotFoundError(f"dtu_eval_root {self.dtu_eval_root} is not a folder",
                                     param="dtu_eval_root")
        if self.surface:
            SurfaceConfig.from_dict(dict(self.surface))  # unknown or bad fields fail here
        return self


# ------------------------------------------------------------------------------------------------
# model, LPIPS, timing
# ------------------------------------------------------------------------------------------------
def make_backend(
    preset: str | None, weights: str | None, device: str = "cpu", overrides: list[str] | None = None
):
    """:func:`voxeltto.pipeline.load_backend` with config ``overrides`` (e.g.
    ``head.decoder.gaussians_per_voxel=1``)."""
    return pipeline.load_backend(preset, weights, device, overrides=overrides or ())


def effective_process_res(opts: EvalOptions) -> int | None:
    """The longest side the evaluation runs at: ``opts.process_res``, 518 under ``paper``, or None
    (the model's own)."""
    if opts.process_res is not None:
        return int(opts.process_res)
    return PAPER_PROCESS_RES if opts.protocol == "paper" else None


def metric_voxels(opts: EvalOptions) -> bool:
    """Whether the evaluated model's voxels are metric: under ``paper``, on a dataset whose cameras
    are in metres (:data:`METRIC_DATASETS`), for a preset whose voxel size is a length in the
    normalised frame (the DA3 presets' 0.002; the paper's 0.002 m, § Ablation Studies). The tiny
    demo preset counts its voxels in pixel footprints and keeps them."""
    if opts.protocol != "paper" or opts.dataset not in METRIC_DATASETS:
        return False
    from voxeltto.build import DEFAULT_PRESET
    from voxeltto.model import VoxelTTOConfig

    return VoxelTTOConfig.preset(opts.preset or DEFAULT_PRESET).head.voxel.size_unit == "frame"


def model_overrides_for(opts: EvalOptions) -> list[str]:
    """The model overrides the evaluated model is built with: under ``paper`` PAPER_CHOICES
    (``tto.*``) and, where :func:`metric_voxels`, ``head.voxel.size_unit=metric`` first, then
    ``process_res`` when it is set (:func:`effective_process_res`), then the user's
    ``model_overrides`` (which therefore win; ``eval.json`` lists them all)."""
    out = paper_overrides() if opts.protocol == "paper" else []
    if metric_voxels(opts):
        out.append("head.voxel.size_unit=metric")
    res = effective_process_res(opts)
    if res is not None:
        out.append(f"process_res={res}")
    return out + list(opts.model_overrides)


def load_lpips(enabled: bool = True, weights: str | None = None, device: str = "cpu"):
    """(LPIPS-VGG network or None, reason it is unavailable or None)."""
    if not enabled:
        return None, "disabled with --no-lpips"

    try:
        return load_lpips_vgg(weights=weights, device=device), None
    except LPIPSWeightsMissing as e:
        return None, str(e)
