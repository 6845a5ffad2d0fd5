"""Browser viewer: a static WebGL2 splat page served from localhost (see :mod:`.page`)."""

from .headless import find_chromium, screenshot
from .pack import FLOATS_PER_SPLAT, pack_gaussians, unpack_splats
from .server import make_server, scene_meta, serve_in_thread, write_static_viewer

__all__ = ["FLOATS_PER_SPLAT", "find_chromium", "make_server", "pack_gaussians", "scene_meta", "screenshot",
           "serve_in_thread", "unpack_splats", "write_static_viewer"]
