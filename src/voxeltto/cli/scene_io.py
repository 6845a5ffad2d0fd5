"""Reading what ``reconstruct`` wrote (scene + cameras) and camera files of any supported format.

The file formats themselves live in :mod:`voxeltto.io` (PLY, cameras.json, COLMAP, nerfstudio);
this module only picks the right reader and says which command produces a missing file.
"""

from __future__ import annotations

from pathlib import Path

from voxeltto.core import Cameras, Gaussians

__all__ = ["check_scene_dir", "is_our_cameras_json", "load_cameras_file", "load_scene", "read_cameras_json",
           "read_ply", "save_cameras_json", "write_ply"]


def read_ply(path: str | Path) -> Gaussians:
    from voxeltto.io.ply import read_ply as _read

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no scene file; run `voxeltto reconstruct --out {path.parent}` "
                                "first")
    return _read(path)


def write_ply(path: str | Path, g: Gaussians) -> None:
    from voxeltto.io.ply import write_ply as _write

    _write(path, g)


def read_cameras_json(path: str | Path) -> tuple[Cameras, list[str]]:
    from voxeltto.io.cameras_json import read_cameras_json as _read

    f = _read(path)
    return f.cameras, list(f.file_paths)


def save_cameras_json(path: str | Path, cameras: Cameras, names: list[str]) -> None:
    from voxeltto.io.cameras_json import write_cameras_json

    write_cameras_json(path, cameras, names)


def is_our_cameras_json(p: Path) -> bool:
    """True for a cameras.json of :mod:`voxeltto.io.cameras_json` (it has ``frames`` like a
    transforms.json, so it is told apart by its ``format`` key)."""
    import json

    from voxeltto.io.cameras_json import FORMAT_NAME

    if not p.is_file() or p.suffix.lower() != ".json":
        return False
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError):
        return False
    if not isinstance(data, dict) or "format" not in data:
        return False
    frames = data.get("frames")
    nerf = isinstance(frames, list) and bool(frames) and isinstance(frames[0], dict) and \
        "transform_matrix" in frames[0]
    # a wrong 'format' is reported by the cameras.json reader, not as a transforms.json problem
    return data.get("format") == FORMAT_NAME or not nerf


def load_cameras_file(path: str | Path) -> tuple[Cameras, list[str]]:
    """Cameras (and view names) from transforms.json, a COLMAP model (folder or file in it) or our
    cameras.json; no images needed. Image sizes come from the file."""
    from voxeltto.data.inputs import detect_cameras_format
    from voxeltto.io import colmap as colmap_io
    from voxeltto.io import nerfstudio as ns_io

    p = Path(path)
    fmt = "cameras_json" if is_our_cameras_json(p) else detect_cameras_format(p)
    if fmt == "colmap":
        model = colmap_io.read_model(p if p.is_dir() else p.parent, points=False)
        cams, names, dist = colmap_io.model_to_cameras(model)
        if any(dist):
            raise ValueError(f"{p}: distorted camera models; renders are pinhole, undistort the model first")
        return cams, names
    if fmt == "nerfstudio":
        frames, _ = ns_io.read_transforms(p)
        if not frames:
            raise ValueError(f"{p}: no frames")
        sizes = {(f.h, f.w) for f in frames}
        if len(sizes) != 1 or None in next(iter(sizes)):
            raise ValueError(f"{p}: every frame needs one common image size (w, h keys) to render without "
                             "images")
        h, w = sizes.pop()
        return ns_io.frames_to_cameras(frames, int(h), int(w)), [f.file_path.name for f in frames]
    return read_cameras_json(p)


def check_scene_dir(scene_dir: str | Path) -> Path:
    """The --scene folder, checked before anything is computed or written."""
    from voxeltto.core.errors import InputError

    d = Path(scene_dir)
    if d.is_file():
        raise InputError(f"--scene {d} is a file; --scene takes the folder that holds scene.ply (the --out "
                         f"folder of `voxeltto reconstruct`): pass {d.parent}")
    if not d.is_dir():
        raise InputError(f"--scene {d}: no such scene folder; pass the --out folder of "
                         "`voxeltto reconstruct`")
    if not (d / "scene.ply").is_file():
        raise InputError(f"{d / 'scene.ply'}: no scene file; run `voxeltto reconstruct --out {d}` first")
    return d


def load_scene(scene_dir: str | Path) -> tuple[Gaussians, Cameras | None, list[str]]:
    """(Gaussians of scene.ply, cameras of cameras.json or None, their names). A scene without
    Gaussians is refused (nothing to render, view or export)."""
    from voxeltto.core.errors import InputError

    d = check_scene_dir(scene_dir)
    g = read_ply(d / "scene.ply")
    if len(g) == 0:
        raise InputError(f"{d / 'scene.ply'} holds no Gaussians (0 vertices): an empty scene, nothing to "
                         "render, view or export; reconstruct it again (more views, other weights)")
    cams, names = (None, [])
    if (d / "cameras.json").is_file():
        cams, names = read_cameras_json(d / "cameras.json")
    return g, cams, names
