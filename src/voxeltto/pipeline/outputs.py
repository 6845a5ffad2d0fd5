"""The scene folder: what :func:`write_reconstruction` writes for a :class:`Reconstruction` and
what ``render`` / ``view`` / ``export`` read back (:func:`load_scene`).

Folder contents (``voxeltto reconstruct --help``): ``scene.ply`` (3DGS PLY), ``cameras.json``,
``colmap/`` (COLMAP text model), ``depth/`` and ``conf/`` (``.npy`` + colourised ``.png`` per view),
``renders/`` (the input views re-rendered, ``<stem>.png`` + ``<stem>_depth.npy``), ``summary.json``
and ``report.html``. File stems come from the view names (:func:`view_stem`, :func:`unique_stems`).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import InputError
from voxeltto.io import colmap as colmap_io
from voxeltto.io.atomic import atomic_write_text
from voxeltto.io.cameras_json import read_cameras_json, write_cameras_json
from voxeltto.io.media import colorize_depth, save_png
from voxeltto.io.outdir import staged_output
from voxeltto.io.ply import read_ply, write_ply
from voxeltto.report import write_report
from voxeltto.viewer import viewable, write_static_viewer

from .backend import say
from .scene import Reconstruction

__all__ = ["check_scene_dir", "load_scene", "unique_stems", "view_stem", "write_outputs",
           "write_reconstruction"]


def view_stem(name: str) -> str:
    """A file stem for a view name ("sub/dir/img 01.png" -> "sub__dir__img_01")."""
    stem = Path(name).with_suffix("").as_posix() if Path(name).suffix else name
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem.replace("/", "__"))
    return safe.strip(".") or "view"


def _json_default(o):
    if isinstance(o, Tensor):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _finite(x: Any) -> Any:
    """JSON has no NaN/inf: write them as null (and say so by their absence)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def write_reconstruction(rec: Reconstruction, out_dir: str | Path, *, report: bool = True,
                         progress: bool = True, report_extra: dict[str, Any] | None = None,
                         inputs: list[str | Path] | tuple = ()) -> dict[str, str]:
    """Write every output of ``rec`` as the folder ``out_dir`` (see ``voxeltto reconstruct --help``).

    report_extra: more keyword arguments of :func:`voxeltto.report.build_report` (e.g. the demo's
    ``test_gt``, ``test_renders``, ``test_names``, ``metrics``, ``title``). inputs: the run's
    input paths, which ``out_dir`` must not be or hold.

    ``out_dir`` must be missing, empty or a previous output (:func:`voxeltto.io.outdir.check_output_dir`,
    which callers should also run before computing). Everything is written into a hidden sibling
    folder and swapped in as a whole (:func:`voxeltto.io.outdir.staged_output`): on failure or an
    interrupt the previous output stays as it was. Returns {what: path}.
    """
    say(progress, f"writing outputs to {out_dir} ...")
    with staged_output(out_dir, inputs=inputs, command="reconstruct") as stage:
        files = write_outputs(rec, stage, report=report, progress=progress, report_extra=report_extra)
    out = Path(out_dir)
    return {k: str(out / v) for k, v in files.items()}


def write_outputs(rec: Reconstruction, folder: Path, *, report: bool = True, progress: bool = True,
                  report_extra: dict[str, Any] | None = None) -> dict[str, str]:
    """Write the outputs of ``rec`` into the existing empty ``folder`` (a staging folder);
    returns {what: name inside it}."""
    stage = Path(folder)
    t0 = time.perf_counter()
    stems = unique_stems(rec.views.names)
    write_ply(stage / "scene.ply", rec.gaussians,
              extra=None if rec.gaussian_conf is None else {"confidence": rec.gaussian_conf})
    write_cameras_json(stage / "cameras.json", rec.cameras, list(rec.views.names))
    model = colmap_io.cameras_to_model(rec.cameras.to(dtype=torch.float64), list(rec.views.names))
    colmap_io.write_model(model, stage / "colmap", binary=False)
    for sub in ("depth", "conf", "renders"):
        (stage / sub).mkdir()
    for i in tqdm(range(len(rec.views)), desc="write", disable=not progress, leave=False):
        s = stems[i]
        np.save(stage / "depth" / f"{s}.npy", rec.depth[i].numpy().astype(np.float32))
        save_png(stage / "depth" / f"{s}.png", colorize_depth(rec.depth[i]))
        np.save(stage / "conf" / f"{s}.npy", rec.conf[i].numpy().astype(np.float32))
        c = rec.conf[i]
        save_png(stage / "conf" / f"{s}.png", colorize_depth(1.0 / c.clamp_min(1e-6), lo=0.0, hi=1.0))
        save_png(stage / "renders" / f"{s}.png", rec.renders[i])
        np.save(stage / "renders" / f"{s}_depth.npy", rec.render_depth[i].numpy().astype(np.float32))
    files = {"scene": "scene.ply", "cameras": "cameras.json", "colmap": "colmap", "depth": "depth",
             "conf": "conf", "renders": "renders", "summary": "summary.json"}
    if report:
        kw = {"inputs": rec.views.images, "renders": rec.renders, "depths": rec.depth,
              "names": list(rec.views.names), **(report_extra or {})}
        if viewable(rec.gaussians):  # else there is nothing to view
            write_static_viewer(stage / "viewer.html", rec.gaussians, rec.cameras)
            files["viewer"] = kw["viewer"] = "viewer.html"
        write_report(stage / "report.html", rec.summary, **kw)
        files["report"] = "report.html"
    rec.summary["timings_s"]["write"] = round(time.perf_counter() - t0, 4)
    rec.summary["files"] = files
    text = json.dumps(_finite(rec.summary), indent=2, default=_json_default)
    atomic_write_text(stage / "summary.json", text)
    return files


def unique_stems(names: list[str]) -> list[str]:
    """:func:`view_stem` of every name, made unique with ``_1``, ``_2`` ... suffixes."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        s = view_stem(n)
        k = seen.get(s, 0)
        seen[s] = k + 1
        out.append(s if k == 0 else f"{s}_{k}")
    return out


def check_scene_dir(scene_dir: str | Path) -> Path:
    """The folder of a scene (a ``reconstruct`` output), checked before anything is computed or written."""
    d = Path(scene_dir)
    if d.is_file():
        raise InputError(f"scene {d} is a file; a scene is the folder that holds scene.ply (the output "
                         f"folder of `voxeltto reconstruct`): pass {d.parent}")
    if not d.is_dir():
        raise InputError(f"scene {d}: no such scene folder; pass the output folder of `voxeltto reconstruct`")
    if not (d / "scene.ply").is_file():
        raise InputError(f"{d / 'scene.ply'}: no scene file; run `voxeltto reconstruct --out {d}` first")
    return d


def load_scene(scene_dir: str | Path) -> tuple[Gaussians, Cameras | None, list[str]]:
    """(Gaussians of scene.ply, cameras of cameras.json or None, their names). A scene without
    Gaussians is refused (nothing to render, view or export)."""
    d = check_scene_dir(scene_dir)
    g = read_ply(d / "scene.ply")
    if len(g) == 0:
        raise InputError(f"{d / 'scene.ply'} holds no Gaussians (0 vertices): an empty scene, nothing to "
                         "render, view or export; reconstruct it again (more views, other weights)")
    cams, names = (None, [])
    if (d / "cameras.json").is_file():
        f = read_cameras_json(d / "cameras.json")
        cams, names = f.cameras, list(f.file_paths)
    return g, cams, names
