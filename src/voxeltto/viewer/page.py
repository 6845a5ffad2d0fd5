"""The viewer page: the scene drawn by Spark (``@sparkjsdev/spark`` on three.js), SH bands included.

The page is a canvas, a status line and one script, ``vendor/viewer.bundle.js``: the project's
``web/viewer/viewer.js`` (camera, orbit controls, loading) bundled by esbuild with Spark and
three.js at the versions pinned in ``web/viewer/package.json`` (``npm ci && npm run build``
there rebuilds it byte for byte; the test suite checks that). Their licences are in
``vendor/LICENSES.md``. The page reads the scene either from ``window.VOXELTTO_SCENE`` (the
offline file: the scene file embedded as base64) or from ``scene.json`` and the file it names
(served). Spark parses PLY, SPZ, ``.splat`` and PlayCanvas's formats itself.

Conventions: ``scene.json`` carries the first input camera as OpenCV world-to-camera rotation,
centre and pixel focal length (:func:`voxeltto.viewer.server.scene_meta`); the page turns it into
a three.js camera by flipping the camera's y and z axes.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

__all__ = ["BUNDLE_NAME", "bundle_js", "viewer_page"]

BUNDLE_NAME = "viewer.bundle.js"

_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>VoxelTTO viewer</title>
<style>
html,body{margin:0;height:100%;background:#141414;overflow:hidden;font:12px sans-serif;color:#ccc}
canvas{display:block;width:100%;height:100%}
#status{position:absolute;left:8px;top:6px;pointer-events:none}
#help{position:absolute;left:8px;bottom:6px;pointer-events:none;opacity:.7}
</style></head><body>
<canvas id="c"></canvas><div id="status">loading...</div>
<div id="help">drag: orbit &middot; shift+drag / right-drag: pan &middot; wheel: zoom &middot; r: reset</div>
__SCENE__
__SCRIPT__
</body></html>
"""


@lru_cache(maxsize=1)
def bundle_js() -> str:
    """The vendored viewer bundle (Spark + three.js + web/viewer/viewer.js), as text."""
    text = (resources.files("voxeltto.viewer") / "vendor" / BUNDLE_NAME).read_text(encoding="utf-8")
    if "</script" in text.lower() or "<!--" in text:  # it could not be inlined as it is
        raise RuntimeError(f"{BUNDLE_NAME} contains '</script' or '<!--'; rebuild it (web/viewer)")
    return text


def _json_in_script(obj) -> str:
    # inside <script>, "</script" (any case) would end the element and "<!--" start an escaped
    # state; in JSON strings "<\/" and "<\u0021--" mean the same characters
    return json.dumps(obj).replace("</", "<\\/").replace("<!--", "<\\u0021--")


def viewer_page(*, embed: dict | None = None, inline_bundle: bool = True) -> str:
    """The page's HTML. ``embed``: ``{"meta": ..., "data": base64}`` for an offline page, or None to
    fetch ``scene.json``; ``inline_bundle``: the bundle inside the page (offline) or loaded from
    ``viewer.bundle.js`` beside it (served)."""
    scene = "" if embed is None else f"<script>window.VOXELTTO_SCENE = {_json_in_script(embed)};</script>"
    script = (f"<script>{bundle_js()}</script>" if inline_bundle
              else f'<script src="{BUNDLE_NAME}"></script>')
    return _PAGE.replace("__SCENE__", scene, 1).replace("__SCRIPT__", script, 1)
