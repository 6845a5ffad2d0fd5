"""Pose-supervised test-time optimisation (TTO) of the VFM's LoRA adapters.

The public entry points, the only names the layers above use (``tests/test_layers.py``):
:func:`run_tto` (TTO, alignment to the given cameras and the lift preparation of one run),
:func:`prepare_lift_over` (the lift preparation of several runs' views at once) and
:func:`head_frame` (the head's frame of a set of cameras), with their settings
(:class:`TTOConfig`, :data:`PAPER_CHOICES`), their result (:class:`TTOResult`) and the Adam update
the project's optimisation loops share (:class:`Adam`). The parts (losses, alignment, scale fit,
refinement) are in their modules.
"""

from .adam import Adam
from .config import PAPER_CHOICES, TTOConfig
from .loop import TTOResult, head_frame, prepare_lift_over, run_tto

__all__ = ["PAPER_CHOICES", "Adam", "TTOConfig", "TTOResult", "head_frame", "prepare_lift_over", "run_tto"]
