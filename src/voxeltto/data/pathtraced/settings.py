"""The generator's fixed settings: its name and version, the scene kinds, the camera and the
path tracer's budget."""

from __future__ import annotations

GENERATOR = "voxeltto-pathtraced"
GENERATOR_VERSION = 1
KINDS = ("room", "object", "outdoor")
DEFAULT_SEED_BASE = 7_000_000
FOCAL_FRACTION = 0.9  # fx = fy = 0.9 * width (horizontal FoV 58.1 degrees); principal point centred
NEAR_CLIP = 0.01
FAR_CLIP = 10_000.0
MAX_DEPTH = 5  # Mitsuba's path depth: emission + direct light + 3 indirect bounces
DEFAULT_SPP = {"room": 49, "object": 36, "outdoor": 64}  # ~35 dB noise floor or better, ~24 min in all
TARGET_MEAN = 0.45  # mean sRGB value the per-scene exposure aims at
VARIANT = "scalar_rgb"  # the LLVM variants need a newer LLVM than this machine has
