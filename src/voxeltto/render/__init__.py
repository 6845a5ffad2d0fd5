"""Differentiable Gaussian renderers: stochastic solid (V, median depth) and 3DGS rasterisation (R).

``render(gaussians, cameras, mode="V"|"R")`` -> :class:`RenderOutput`. The PyTorch reference
(:mod:`.reference`) is the definition; :mod:`.triton_r` is a fused Triton kernel for R.
"""

from .api import RENDER_MODES, RenderMode, RenderOutput, check_mode, render, triton_available
from .median import log_transmittance, median_depth
from .reference import ray_peaks

__all__ = ["RENDER_MODES", "RenderMode", "RenderOutput", "check_mode", "log_transmittance", "median_depth",
           "ray_peaks", "render", "triton_available"]
