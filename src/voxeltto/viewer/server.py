"""Serve the viewer page for one scene from localhost, or write it as one offline HTML file."""

from __future__ import annotations

import base64
import ipaddress
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import torch

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import InputError
from voxeltto.io.atomic import atomic_write_text

from .pack import FLOATS_PER_SPLAT, pack_gaussians
from .page import PAGE_HTML

__all__ = ["scene_meta", "make_server", "serve_in_thread", "write_static_viewer"]


def scene_meta(g: Gaussians, camera: Cameras | None = None, *, count: int | None = None) -> dict:
    """The page's ``scene.json``: splat count, robust centre and radius, optional first camera."""
    m = g.means.detach().to("cpu", torch.float64)
    if len(m) == 0:
        raise InputError("the scene has no Gaussians to view")
    centre = m.median(dim=0).values
    radius = float((m - centre).norm(dim=-1).quantile(0.9)) if len(m) > 1 else 1.0
    meta = {"count": int(count if count is not None else len(m)), "center": centre.tolist(),
            "radius": max(radius, 1e-6), "camera": None}
    if camera is not None:
        c = camera[0].to("cpu", torch.float64)
        meta["camera"] = {"R": c.R[0].tolist(), "center": c.centers[0].tolist(), "fy": float(c.fy[0]),
                          "height": c.height, "width": c.width}
    return meta


def _payload(g: Gaussians, camera: Cameras | None) -> tuple[dict, bytes]:
    data = pack_gaussians(g)
    n = len(data) // (4 * FLOATS_PER_SPLAT)
    if n == 0:
        raise InputError("every Gaussian is fully transparent (opacity < 1/255): nothing to view")
    return scene_meta(g, camera, count=n), data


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
                port: int = 0) -> ThreadingHTTPServer:
    """An HTTP server (not started) for ``/``, ``/scene.json`` and ``/scene.bin``; port 0 picks one."""
    meta, data = _payload(g, camera)
    routes = {
        "/": ("text/html; charset=utf-8", PAGE_HTML.encode("utf-8")),
        "/index.html": ("text/html; charset=utf-8", PAGE_HTML.encode("utf-8")),
        "/scene.json": ("application/json", json.dumps(meta).encode("utf-8")),
        "/scene.bin": ("application/octet-stream", data),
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


def write_static_viewer(path: str | Path, g: Gaussians, camera: Cameras | None = None) -> Path:
    """One self-contained HTML file (scene embedded as base64) that opens offline."""
    meta, data = _payload(g, camera)
    embed = "window.VOXELTTO_EMBED = " + json.dumps(
        {"meta": meta, "data": base64.b64encode(data).decode("ascii")}) + ";"
    path = Path(path)
    atomic_write_text(path, PAGE_HTML.replace("/*__EMBED__*/", embed, 1))
    return path
