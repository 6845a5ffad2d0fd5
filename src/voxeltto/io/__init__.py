"""File formats and safe writes (PLY, COLMAP, cameras.json, images)."""

from .atomic import atomic_path, atomic_write_bytes, atomic_write_text

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text"]
