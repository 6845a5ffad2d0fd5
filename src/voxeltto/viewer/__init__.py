"""Browser viewer: the scene drawn by Spark (vendored), served from localhost or as one offline page."""

from .headless import ViewerError, find_chromium, screenshot
from .page import viewer_page
from .server import (
    VIEWER_FORMATS,
    make_server,
    scene_bytes,
    scene_meta,
    serve_in_thread,
    viewable,
    write_static_viewer,
)

__all__ = ["VIEWER_FORMATS", "ViewerError", "find_chromium", "make_server", "scene_bytes", "scene_meta",
           "screenshot", "serve_in_thread", "viewable", "viewer_page", "write_static_viewer"]
