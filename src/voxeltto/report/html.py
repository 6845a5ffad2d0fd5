"""A self-contained HTML report of one run: every image is embedded as a base64 PNG and the TTO
curve is inline SVG, so the file opens offline and can be mailed as is."""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from voxeltto.io.atomic import atomic_write_text
from voxeltto.io.media import colorize_depth, png_bytes

__all__ = ["build_report", "loss_curve_svg", "write_report"]

_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{font-size:22px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3}td.k,th.k{text-align:left}
.grid{display:flex;flex-wrap:wrap;gap:10px}.cell{font-size:12px;text-align:center}
.cell img{display:block;max-width:260px;image-rendering:pixelated;border:1px solid #ccc}
"""


def _img_tag(img, alt: str) -> str:
    data = base64.b64encode(png_bytes(img)).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}"
    return html.escape(str(v))


def _table(rows: Mapping[str, Any], head: tuple[str, ...] = ("", "value")) -> str:
    """Flat mapping -> 2-column table; a mapping of mappings -> one column per inner key."""
    if not rows:
        return "<p>(none)</p>"
    if all(isinstance(v, Mapping) for v in rows.values()):
        cols: list[str] = []
        for v in rows.values():
            cols += [k for k in v if k not in cols]
        out = ['<table><tr><th class="k"></th>' + "".join(f"<th>{html.escape(c)}</th>" for c in cols)
               + "</tr>"]
        for name, v in rows.items():
            out.append(f'<tr><td class="k">{html.escape(str(name))}</td>'
                       + "".join(f"<td>{_fmt(v.get(c, ''))}</td>" for c in cols) + "</tr>")
        return "".join(out) + "</table>"
    out = [f'<table><tr><th class="k">{html.escape(head[0])}</th><th>{html.escape(head[1])}</th></tr>']
    for k, v in rows.items():
        out.append(f'<tr><td class="k">{html.escape(str(k))}</td><td>{_fmt(v)}</td></tr>')
    return "".join(out) + "</table>"


def loss_curve_svg(values: Sequence[float], *, width: int = 420, height: int = 200, pad: int = 36) -> str:
    """Inline SVG line plot of a loss curve (x: step, y: loss, linear axes with min/max labels)."""
    v = np.asarray([float(x) for x in values], dtype=float)
    ok = np.isfinite(v)
    if not ok.any():
        return "<p>(no finite loss values)</p>"
    lo, hi = float(v[ok].min()), float(v[ok].max())
    span = hi - lo if hi > lo else 1.0
    n = len(v)
    pts = []
    for i, y in enumerate(v):
        if not math.isfinite(y):
            continue
        px = pad + (width - 2 * pad) * (i / max(n - 1, 1))
        py = height - pad - (height - 2 * pad) * ((y - lo) / span)
        pts.append(f"{px:.2f},{py:.2f}")
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="curve">'
        f'<rect x="0" y="0" width="{width}" height="{height}" fill="#fff" stroke="#ccc"/>'
        f'<line x1="{pad}" y1="{height - pad}" x2="{width - pad}" y2="{height - pad}" stroke="#888"/>'
        f'<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{height - pad}" stroke="#888"/>'
        f'<polyline fill="none" stroke="#c33" stroke-width="2" points="{" ".join(pts)}"/>'
        f'<text x="2" y="{pad + 4}" font-size="11">{hi:.6g}</text>'
        f'<text x="2" y="{height - pad + 4}" font-size="11">{lo:.6g}</text>'
        f'<text x="{pad}" y="{height - pad + 16}" font-size="11">0</text>'
        f'<text x="{width - pad - 10}" y="{height - pad + 16}" font-size="11">{n - 1}</text>'
        f'<text x="{width / 2 - 20:.0f}" y="{height - 6}" font-size="11">TTO step</text></svg>'
    )


def _grid(title: str, images, names: Sequence[str], depth: bool = False) -> str:
    if images is None:
        return ""
    cells = []
    for i, img in enumerate(images):
        name = names[i] if i < len(names) else f"{i:05d}"
        if depth and not (isinstance(img, np.ndarray) and img.dtype == np.uint8):
            img = colorize_depth(img)
        cells.append(f'<div class="cell">{_img_tag(img, f"{title} {name}")}{html.escape(name)}</div>')
    return f"<h2>{html.escape(title)}</h2><div class=\"grid\">{''.join(cells)}</div>"


def build_report(summary: Mapping[str, Any], *, title: str = "VoxelTTO reconstruction",
                 inputs: Tensor | None = None, renders: Tensor | None = None,
                 depths: Tensor | Sequence | None = None, names: Sequence[str] | None = None,
                 test_gt: Tensor | None = None, test_renders: Tensor | None = None,
                 test_names: Sequence[str] | None = None, metrics: Mapping[str, Any] | None = None,
                 viewer: str | None = None) -> str:
    """The report page as a string.

    summary: the run's ``summary.json`` content (timings_s, counts, tto, ...); inputs / renders:
    (N, 3, H, W) in [0, 1]; depths: (N, H, W) raw depth (colourised here) or uint8 images;
    test_gt / test_renders: held-back views and their renders; metrics: a flat or nested mapping
    (e.g. ``{"input views": {"PSNR": 27.1}, "test views": {...}}``); viewer: the name of the
    offline viewer page beside the report (:func:`voxeltto.viewer.write_static_viewer`), shown in a
    frame (a page beside it, so the report itself stays small and opens as fast as before).
    """
    names = list(names or [])
    parts = [f"<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(title)}"
             f"</title><style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    metrics = metrics if metrics is not None else summary.get("metrics")
    if metrics:
        parts.append("<h2>Metrics</h2>" + _table(metrics))
    tto = summary.get("tto")
    if tto:
        parts.append("<h2>Test-time optimization</h2>")
        errs = {k: tto[k] for k in ("rot_err_deg", "trans_err") if isinstance(tto.get(k), Mapping)}
        if errs:
            parts.append(_table(errs))
        if tto.get("loss"):
            parts.append(loss_curve_svg(tto["loss"]))
    if summary.get("counts"):
        parts.append("<h2>Counts</h2>" + _table(summary["counts"]))
    if summary.get("timings_s"):
        parts.append("<h2>Time per stage (s)</h2>" + _table(summary["timings_s"], ("stage", "seconds")))
    if viewer:
        src = html.escape(viewer, quote=True)
        style = "width:100%;max-width:960px;height:540px;border:0;background:#141414"
        parts.append(f'<h2>Scene</h2><iframe src="{src}" title="scene viewer" style="{style}"></iframe>'
                     f'<p><a href="{src}">open the viewer in its own window</a> (drag: orbit, shift+drag: '
                     'pan, wheel: zoom, r: reset)</p>')
    parts.append(_grid("Input views", inputs, names))
    parts.append(_grid("Renders of the input views", renders, names))
    parts.append(_grid("Depth", depths, names, depth=True))
    tn = list(test_names or [])
    parts.append(_grid("Test views (ground truth)", test_gt, tn))
    parts.append(_grid("Test views (rendered)", test_renders, tn))
    parts.append("</body></html>\n")
    return "".join(parts)


def write_report(path: str | Path, summary: Mapping[str, Any], **kw) -> Path:
    """Write :func:`build_report` to ``path`` atomically; returns the path."""
    path = Path(path)
    atomic_write_text(path, build_report(summary, **kw))
    return path
