"""Serve the viewer page for one scene from localhost, or write it as one offline HTML file.

Served: ``/`` (the page), ``/viewer.bundle.js``, ``/scene.json`` (:func:`scene_meta`) and the scene
file it names (``scene.ply``: the scene's own PLY bytes when given, else the Gaussians written as
PLY). Offline: the page with the bundle inline and the scene embedded as SPZ (about a tenth of the
PLY's size; PSNR of the round trip in BENCHMARKS.md) or PLY.
"""

from __future__ import annotations

import base64
import ipaddress
import json
import tempfile
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import torch

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import InputError
from voxeltto.io.atomic import atomic_write_text
from voxeltto.io.ply import write_ply

from .page import BUNDLE_NAME, bundle_js, viewer_page

__all__ = ["VIEWER_FORMATS", "make_server", "scene_bytes", "scene_meta", "serve_in_thread", "viewable",
           "write_static_viewer"]

VIEWER_FORMATS = ("ply", "spz")  # what the page hands to Spark


def viewable(g: Gaussians) -> bool:
    """Whether any Gaussian is visible at all (opacity >= 1/255, the viewer's cut-off)."""
    return bool((g.opacities.detach() >= 1.0 / 255.0).any())


def scene_meta(g: Gaussians, camera: Cameras | None = None, *, fmt: str = "ply") -> dict:
    """The page's ``scene.json``: splat count, robust centre and radius, the scene file's name and
    type, and the first camera (OpenCV world-to-camera rotation, centre, pixel focal) if given."""
    m = g.means.detach().to("cpu", torch.float64)
    if len(m) == 0:
        raise InputError("the scene has no Gaussians to view")
    if not viewable(g):
        raise InputError("every Gaussian is fully transparent (opacity < 1/255): nothing to view")
    centre = m.median(dim=0).values
    radius = float((m - centre).norm(dim=-1).quantile(0.9)) if len(m) > 1 else 1.0
    meta = {"count": len(m), "center": centre.tolist(), "radius": max(radius, 1e-6), "camera": None,
            "file": f"scene.{fmt}", "type": fmt}
    if camera is not None:
        c = camera[0].to("cpu", torch.float64)
        meta["camera"] = {"R": c.R[0].tolist(), "center": c.centers[0].tolist(), "fy": float(c.fy[0]),
                          "height": c.height, "width": c.width}
    return meta


def scene_bytes(g: Gaussians, fmt: str = "ply") -> bytes:
    """The Gaussians as a file the page loads: a reference-layout PLY or SPZ."""
    if fmt == "spz":
        from voxeltto.io.spz import gaussians_to_spz_bytes

        return gaussians_to_spz_bytes(g)
    if fmt != "ply":
        raise InputError(f"viewer scene format must be one of {VIEWER_FORMATS}, got {fmt!r}")

    with tempfile.TemporaryDirectory(prefix="voxeltto-view-") as d:
        return write_ply(Path(d) / "scene.ply", g).read_bytes()


_LOCAL_NAMES = ("localhost", "127.0.0.1", "::1")


def host_allowed(header: str | None, bound: str, port: int) -> bool:
    """Whether a request's ``Host:`` header names this server. A page of another site whose name
    was re-pointed at this machine (DNS rebinding) sends its own name and is refused: the header
    must name the bound address or, for a loopback / wildcard binding, localhost or an IP
    literal, with the server's port."""
    if not header:
        return False
    name, sep, p = header.rpartition(":")
    if not sep or not p.isdigit() or int(p) != port or (name.count(":") and not name.startswith("[")):
        return False
    name = name.strip("[]").lower()
    if name == bound.lower():
        return True
    if bound in ("0.0.0.0", "::", "") or bound in _LOCAL_NAMES:
        if name in _LOCAL_NAMES:
            return True
        if bound in ("0.0.0.0", "::", ""):
            try:
                ipaddress.ip_address(name)
                return True
            except ValueError:
                return False
    return False


def make_server(g: Gaussians, camera: Cameras | None = None, *, host: str = "127.0.0.1",
                port: int = 0, data: bytes | None = None) -> ThreadingHTTPServer:
    """An HTTP server (not started) for the page, its bundle, ``scene.json`` and ``scene.ply``;
    ``data``: the scene's own PLY file (else ``g`` is written as one); port 0 picks one."""
    meta = scene_meta(g, camera, fmt="ply")
    page = viewer_page(inline_bundle=False).encode("utf-8")
    routes = {
        "/": ("text/html; charset=utf-8", page),
        "/index.html": ("text/html; charset=utf-8", page),
        f"/{BUNDLE_NAME}": ("text/javascript; charset=utf-8", bundle_js().encode("utf-8")),
        "/scene.json": ("application/json", json.dumps(meta).encode("utf-8")),
        "/" + meta["file"]: ("application/octet-stream", data if data is not None else scene_bytes(g, "ply")),
    }

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (http.server API)
            if not host_allowed(self.headers.get("Host"), self.server.server_address[0],
                                self.server.server_address[1]):
                self.send_error(403, "unexpected Host header")
                return
            route = routes.get(self.path.split("?", 1)[0])
            if route is None:
                self.send_error(404)
                return
            ctype, body = route
            self.send_response(200)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):  # keep the terminal for the URL and errors
            pass

    return ThreadingHTTPServer((host, port), Handler)


def serve_in_thread(g: Gaussians, camera: Cameras | None = None, **kw) -> tuple[ThreadingHTTPServer, str]:
    """Start :func:`make_server` on a daemon thread; returns the server and its URL."""
    srv = make_server(g, camera, **kw)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    host, port = srv.server_address[:2]
    return srv, f"http://{host}:{port}/"


def write_static_viewer(path: str | Path, g: Gaussians, camera: Cameras | None = None, *,
                        fmt: str = "spz") -> Path:
    """One self-contained HTML file (bundle inline, scene embedded as base64 ``fmt``) that opens
    offline, from the file system."""
    meta = scene_meta(g, camera, fmt=fmt)
    embed = {"meta": meta, "data": base64.b64encode(scene_bytes(g, fmt)).decode("ascii")}
    path = Path(path)
    atomic_write_text(path, viewer_page(embed=embed))
    return path
