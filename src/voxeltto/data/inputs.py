"""Generic inputs: a folder (or list) of images, with cameras from COLMAP, nerfstudio or none.

:func:`load_input` is what the CLI calls. Matching images to cameras is by file name (the path
relative to the image folder, else the base name). Nothing is dropped silently: images without
a camera, or cameras whose image is missing, raise unless ``skip_unmatched=True`` (then the
skipped names are listed in ``views.meta["skipped"]``).

Without cameras, views get placeholder cameras (identity poses, 60 degree horizontal FoV,
centred principal point) and ``meta["has_cameras"] = False``; the model predicts real ones.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from voxeltto.core import Cameras, make_w2c, quat_to_rotmat
from voxeltto.core.errors import InputError
from voxeltto.io import colmap as colmap_io
from voxeltto.io import nerfstudio as ns_io
from voxeltto.io.cameras_json import FORMAT_NAME, read_cameras_json
from voxeltto.io.images import (
    fit_to_size,
    list_images,
    load_depth_png,
    load_image,
    natural_key,
    save_depth_png,
    save_image,
    transform_K,
    transform_map,
)

from .views import Views

__all__ = [
    "apply_masks",
    "load_input",
    "load_colmap_views",
    "load_nerfstudio_views",
    "load_image_folder",
    "assemble_views",
    "placeholder_cameras",
    "detect_cameras_format",
    "CAMERA_FORMATS",
    "CameraFormat",
    "load_cameras_file",
    "load_cameras_json_views",
    "write_colmap_scene",
    "write_nerfstudio_scene",
]


def _posed_meta(source: str, skipped, paths, **extra) -> dict:
    """``Views.meta`` of views read with a camera file: where from, what was skipped, the image
    paths, and the format's own keys."""
    return {"source": source, **extra, "has_cameras": True, "skipped": skipped,
            "paths": [str(f) for f in paths]}


def placeholder_cameras(n: int, height: int, width: int, hfov_deg: float = 60.0) -> Cameras:
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    K = torch.tensor([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]]).expand(n, 3, 3).clone()
    return Cameras(torch.eye(4).expand(n, 4, 4).clone(), K, height, width)


_CONTROL = {"\n": "a newline", "\r": "a carriage return", "\t": "a tab"}


def _check_names(files: list[Path], folder: Path | None) -> None:
    """Before any work: every view name (the path relative to the folder, else the base name) is
    distinct and can be written into every output, the COLMAP text model included (one name per
    line, read up to the line's end: no control characters, no leading or trailing spaces)."""
    seen: dict[str, Path] = {}
    for f in files:
        name = f.relative_to(folder).as_posix() if folder is not None else f.name
        bad = next((c for c in name if ord(c) < 0x20 or ord(c) == 0x7F), None)
        if bad is not None:
            what = _CONTROL.get(bad, f"control character {bad!r}")
            raise InputError(f"image file name {name!r} holds {what}, which the outputs' camera files "
                             "(COLMAP images.txt, one name per line) cannot carry; rename the file")
        if name != name.strip() or any(part != part.strip() for part in name.split("/")):
            raise InputError(f"image file name {name!r} starts or ends with a space, which the COLMAP text "
                             "model cannot carry; rename the file")
        if name in seen:
            raise InputError(f"two images have the same file name {name!r} ({seen[name]} and {f}); view "
                             "names must be distinct: rename one, or put the images in one folder")
        seen[name] = f


def _resolve_images(images: str | Path | list) -> tuple[list[Path], Path | None, bool]:
    """(files, their common folder or None, whether the user named a folder); the names are
    checked (:func:`_check_names`)."""
    files, folder, given = _list_images(images)
    _check_names(files, folder)
    return files, folder, given


def _list_images(images: str | Path | list) -> tuple[list[Path], Path | None, bool]:
    if isinstance(images, str | Path):
        p = Path(images)
        if p.is_dir():
            files = list_images(p)
            if not files:
                raise InputError(f"{p}: folder holds no image files (.png, .jpg, .tif, ...)")
            return files, p, True
        if p.is_file():
            return [p], p.parent, False
        raise InputError(f"{p}: no such file or folder")
    files = [Path(x) for x in images]
    if not files:
        raise InputError("no image files given")
    for f in files:
        if f.is_dir():
            raise InputError(f"{f} is a folder: pass either one folder of images or image files, not both")
        if not f.is_file():
            raise InputError(f"{f}: image file does not exist")
    return files, None, False


def assemble_views(
    imgs: list[Tensor],
    Ks: list[Tensor],
    w2cs: list[Tensor],
    names: list[str],
    *,
    depths: list[Tensor | None] | None = None,
    masks: list[Tensor | None] | None = None,
    size_policy: str = "auto",
    size: tuple[int, int] | None = None,
    meta: dict | None = None,
) -> Views:
    """Views from per-view images (3, h_i, w_i) with intrinsics K_i for *their own* size;
    the common size comes from the image size policy and K, depth, masks follow the transform."""
    out, tfs = fit_to_size(imgs, names, size_policy=size_policy, size=size)
    H, W = out.shape[-2:]
    K = torch.stack([transform_K(k.double(), tf) for k, tf in zip(Ks, tfs)])
    cams = Cameras(torch.stack([w.double() for w in w2cs]).float(), K.float(), H, W)

    def maps(xs):
        if xs is None or any(x is None for x in xs):
            return None
        return torch.stack([transform_map(x, tf) for x, tf in zip(xs, tfs)])

    return Views(out, cams, maps(depths), names, dict(meta or {}), maps(masks))


def _scaled_K(K: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int], what: str) -> Tensor:
    (h0, w0), (h, w) = from_hw, to_hw
    if (h0, w0) != (h, w):
        if abs((w / h) / (w0 / h0) - 1.0) > 0.01:
            raise InputError(f"{what}: image is {h}x{w} but its camera is {h0}x{w0} (different aspect ratio)")
    S = np.diag([w / w0, h / h0, 1.0])
    return torch.from_numpy(S @ K)


def _match(
    files: list[Path], folder: Path | None, names: list[str], skip: bool, folder_given: bool, what: str
) -> tuple[list[tuple[str, Path]], list[str]]:
    by_rel, by_base = {}, {}
    for f in files:
        if folder is not None:
            try:
                by_rel[f.relative_to(folder).as_posix()] = f
            except ValueError:
                pass
        by_base.setdefault(f.name, []).append(f)
    pairs, skipped, used = [], [], set()
    for n in names:
        f = by_rel.get(n)
        if f is None:
            cands = by_base.get(Path(n).name, [])
            f = cands[0] if len(cands) == 1 else None
        if f is None:
            if folder_given and not skip:
                raise InputError(f"{what}: camera for {n!r} has no image in {folder}",
                                 param="skip_unmatched", value=True, why="to ignore it")
            skipped.append(n)
            continue
        pairs.append((n, f))
        used.add(f)
    extra = [f for f in files if f not in used]
    if extra and not skip:
        raise InputError(
            f"{what}: no camera for image(s) {[str(f) for f in extra[:5]]}",
            param="skip_unmatched", value=True, why="to ignore them"
        )
    skipped += [str(f) for f in extra]
    if not pairs:
        raise InputError(f"{what}: no image matches any camera")
    return pairs, skipped


def load_colmap_views(
    images: str | Path | list,
    model_dir: str | Path,
    *,
    undistort: bool = True,
    size_policy: str = "auto",
    size: tuple[int, int] | None = None,
    skip_unmatched: bool = False,
    background: float = 1.0,
) -> Views:
    """Views of the images registered in a COLMAP model (distorted models undistorted or refused)."""
    model = colmap_io.read_model(model_dir, points=False)
    files, folder, given = _resolve_images(images)
    names = sorted((im.name for im in model.images.values()), key=natural_key)
    pairs, skipped = _match(files, folder, names, skip_unmatched, given, f"COLMAP model {model_dir}")
    by_name = {im.name: im for im in model.images.values()}
    imgs, Ks, w2cs = [], [], []
    for name, f in pairs:
        im = by_name[name]
        cam = model.cameras[im.camera_id]
        K0 = colmap_io.colmap_K(cam)  # refuses unsupported models
        img = load_image(f, background=background)
        h, w = img.shape[-2:]
        K = _scaled_K(K0, (cam.height, cam.width), (h, w), str(f))
        if cam.model not in colmap_io.PINHOLE_MODELS:
            if not undistort:
                raise InputError(
                    f"{f}: camera {cam.id} uses distorted model {cam.model}", param="undistort", value=True,
                    why="to undistort the image",
                )
            img, _ = colmap_io.undistort_image(img, K.numpy(), colmap_io.dist_coeffs(cam))
        imgs.append(img)
        Ks.append(K)
        R = quat_to_rotmat(torch.from_numpy(im.qvec))
        w2cs.append(make_w2c(R, torch.from_numpy(im.tvec)))
    meta = _posed_meta("colmap", skipped, [f for _, f in pairs], model_dir=str(model_dir))
    return assemble_views(
        imgs, Ks, w2cs, [n for n, _ in pairs], size_policy=size_policy, size=size, meta=meta
    )


def _load_depth_file(path: Path, depth_scale: float) -> Tensor:
    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise InputError(f"{path}: unreadable depth .npy ({e})") from e
        d = np.asarray(d, dtype=np.float32)
        if d.ndim == 3 and d.shape[-1] == 1:
            d = d[..., 0]
        if d.ndim != 2:
            raise InputError(f"{path}: depth must be (H, W), got {d.shape}")
        return torch.from_numpy(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0).clip(min=0))
    return load_depth_png(path, depth_scale)


def load_nerfstudio_views(
    transforms: str | Path,
    images: str | Path | list | None = None,
    *,
    image_folder: str | None = None,
    undistort: bool = True,
    load_depth: bool = True,
    depth_scale: float = 1000.0,
    size_policy: str = "auto",
    size: tuple[int, int] | None = None,
    skip_unmatched: bool = False,
    background: float = 1.0,
) -> Views:
    """Views of a transforms.json. ``image_folder`` swaps the first path component of every
    ``file_path`` (DL3DV: "images" -> "images_4"); intrinsics are rescaled to the images found.
    16-bit depth PNGs are divided by ``depth_scale`` (nerfstudio's default unit is mm); .npy
    depth is metres."""
    frames, top = ns_io.read_transforms(transforms)
    if image_folder is not None:
        root = Path(transforms) if Path(transforms).is_dir() else Path(transforms).parent
        for fr in frames:
            parts = Path(fr.rel_path).parts
            fr.file_path = root / Path(image_folder, *(parts[1:] if len(parts) > 1 else parts))
    if images is not None:
        files, folder, given = _resolve_images(images)
        names = [fr.file_path.name if folder is None else fr.file_path.name for fr in frames]
        pairs, skipped = _match(files, folder, names, skip_unmatched, given, f"{transforms}")
        by = {fr.file_path.name: fr for fr in frames}
        sel = [(by[n], f) for n, f in pairs]
    else:
        sel, skipped = [], []
        for fr in frames:
            if not fr.file_path.is_file():
                if not skip_unmatched:
                    raise InputError(f"{transforms}: image {fr.file_path} listed in the file does not exist")
                skipped.append(str(fr.file_path))
                continue
            sel.append((fr, fr.file_path))
        if not sel:
            raise InputError(f"{transforms}: none of the listed images exist")
    imgs, Ks, w2cs, depths, names = [], [], [], [], []
    for fr, f in sel:
        img = load_image(f, background=background)
        h, w = img.shape[-2:]
        cam = ns_io.frames_to_cameras([fr], h, w)
        K = cam.K[0].double()
        if fr.dist:
            if not undistort:
                raise InputError(f"{f}: transforms give distortion {fr.dist}", param="undistort", value=True,
                                 why="to undistort the image")
            img, _ = colmap_io.undistort_image(img, K.numpy(), fr.dist)
        imgs.append(img)
        Ks.append(K)
        w2cs.append(cam.w2c[0].double())
        d = None
        if load_depth and fr.depth_path is not None:
            d = _load_depth_file(fr.depth_path, depth_scale)
            if tuple(d.shape) != (h, w):
                raise InputError(f"{fr.depth_path}: depth is {tuple(d.shape)} but its image is {(h, w)}")
        depths.append(d)
        names.append(f.name)
    meta = {**_posed_meta("nerfstudio", skipped, [f for _, f in sel], transforms=str(transforms)),
            "top": {k: v for k, v in top.items() if isinstance(v, str | int | float)}}
    has_d = any(d is not None for d in depths)
    return assemble_views(
        imgs, Ks, w2cs, names, depths=depths if has_d else None, size_policy=size_policy, size=size, meta=meta
    )


def load_image_folder(
    images: str | Path | list,
    *,
    size_policy: str = "auto",
    size: tuple[int, int] | None = None,
    skip_unreadable: bool = False,
    background: float = 1.0,
) -> Views:
    """Images only: placeholder cameras (see module docstring), ``meta["has_cameras"] = False``."""
    files, folder, _ = _resolve_images(images)
    imgs, names, errors, ok = [], [], [], []
    for f in files:
        try:
            imgs.append(load_image(f, background=background))
        except ValueError as e:
            if not skip_unreadable:
                raise
            errors.append(str(e))
            continue
        ok.append(f)
        names.append(f.relative_to(folder).as_posix() if folder is not None else f.name)
    if not imgs:
        raise InputError("none of the images could be read: " + "; ".join(errors[:3]))
    out, tfs = fit_to_size(imgs, [str(f) for f in ok], size_policy=size_policy, size=size)
    cams = placeholder_cameras(len(out), out.shape[-2], out.shape[-1])
    return Views(
        out,
        cams,
        None,
        names,
        {"source": "images", "has_cameras": False, "skipped": errors, "paths": [str(f) for f in ok]},
    )


def _is_nerfstudio_frames(data: dict) -> bool:
    frames = data.get("frames")
    return isinstance(frames, list) and bool(frames) and isinstance(frames[0], dict) and \
        "transform_matrix" in frames[0]


def detect_cameras_format(path: str | Path) -> str:
    """The :data:`CAMERA_FORMATS` key of a camera file or folder: "colmap" (a model folder, or a
    ``cameras.*`` / ``images.*`` file in one), "nerfstudio" (transforms.json, or a folder holding
    one) or "cameras_json" (ours: told apart from a transforms.json by its ``format`` key)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: cameras file or folder does not exist")
    if p.is_dir():
        if (p / "transforms.json").is_file():
            return "nerfstudio"
        try:
            colmap_io.find_model_dir(p)
            return "colmap"
        except ValueError:
            pass
        raise InputError(f"{p}: folder holds neither a COLMAP model nor a transforms.json")
    if p.suffix.lower() != ".json":
        if p.name.startswith(("cameras.", "images.")) and p.suffix in (".bin", ".txt"):
            return "colmap"
        raise InputError(
            f"{p}: unknown cameras format (expected transforms.json, a COLMAP folder or cameras.json)"
        )
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        return "cameras_json"  # its reader says what is wrong
    if "format" in data:  # ours; a wrong 'format' is reported by the cameras.json reader
        return "cameras_json" if data["format"] == FORMAT_NAME or not _is_nerfstudio_frames(data) \
            else "nerfstudio"
    return "nerfstudio" if "frames" in data else "cameras_json"


def load_input(
    images: str | Path | list,
    cameras: str | Path | None = None,
    *,
    undistort: bool = True,
    size_policy: str = "auto",
    size: tuple[int, int] | None = None,
    skip_unmatched: bool = False,
    skip_unreadable: bool = False,
    background: float = 1.0,
) -> Views:
    """The CLI's input: images (folder, file or list) and optional cameras (any format of
    :data:`CAMERA_FORMATS`, detected by :func:`detect_cameras_format`)."""
    if cameras is None:
        return load_image_folder(
            images, size_policy=size_policy, size=size, skip_unreadable=skip_unreadable, background=background
        )
    fmt = CAMERA_FORMATS[detect_cameras_format(cameras)]
    return fmt.load_views(images, cameras, undistort=undistort, size_policy=size_policy, size=size,
                          skip_unmatched=skip_unmatched, background=background)


def load_cameras_json_views(images: str | Path | list, path: str | Path, *, skip_unmatched: bool = False,
                            size_policy: str = "auto", size: tuple[int, int] | None = None,
                            background: float = 1.0) -> Views:
    """Views of the images a cameras.json (:mod:`voxeltto.io.cameras_json`: pinhole cameras, so
    nothing to undistort) names, matched by file name; intrinsics rescaled to the images found."""
    cf = read_cameras_json(path)
    cams, names = cf.cameras, [Path(n).name for n in cf.file_paths]
    files, folder, given = _resolve_images(images)
    pairs, skipped = _match(files, folder, names, skip_unmatched, given, str(path))
    index = {n: i for i, n in enumerate(names)}
    imgs, Ks, w2cs = [], [], []
    for n, f in pairs:
        img = load_image(f, background=background)
        i = index[n]
        imgs.append(img)
        Ks.append(
            _scaled_K(cams.K[i].double().numpy(), (cams.height, cams.width), tuple(img.shape[-2:]), str(f))
        )
        w2cs.append(cams.w2c[i].double())
    meta = _posed_meta("cameras_json", skipped, [f for _, f in pairs])
    return assemble_views(
        imgs, Ks, w2cs, [n for n, _ in pairs], size_policy=size_policy, size=size, meta=meta
    )


def _colmap_cameras(path: Path) -> tuple[Cameras, list[str]]:
    model = colmap_io.read_model(path if path.is_dir() else path.parent, points=False)
    cams, names, dist = colmap_io.model_to_cameras(model)
    if any(dist):
        raise InputError(f"{path}: distorted camera models; renders are pinhole, undistort the model first")
    return cams, names


def _nerfstudio_cameras(path: Path) -> tuple[Cameras, list[str]]:
    frames, _ = ns_io.read_transforms(path)
    if not frames:
        raise InputError(f"{path}: no frames")
    sizes = {(f.h, f.w) for f in frames}
    if len(sizes) != 1 or None in next(iter(sizes)):
        raise InputError(f"{path}: every frame needs one common image size (w, h keys) to render without "
                         "images")
    h, w = sizes.pop()
    return ns_io.frames_to_cameras(frames, int(h), int(w)), [f.file_path.name for f in frames]


def _cameras_json_cameras(path: Path) -> tuple[Cameras, list[str]]:
    f = read_cameras_json(path)
    return f.cameras, list(f.file_paths)


@dataclass(frozen=True)
class CameraFormat:
    """One camera-file format: ``load_views(images, path, **options)`` -> :class:`Views` (images
    matched to the file's cameras) and ``read_cameras(path)`` -> (Cameras, names) without images
    (image sizes from the file)."""

    name: str
    load_views: Callable[..., Views]
    read_cameras: Callable[[Path], tuple[Cameras, list[str]]]


def _colmap_views(images, path, **kw) -> Views:
    p = Path(path)
    return load_colmap_views(images, p if p.is_dir() else p.parent, **kw)


def _nerfstudio_views(images, path, **kw) -> Views:
    return load_nerfstudio_views(path, images, **kw)


def _cameras_json_views(images, path, *, undistort: bool = True, **kw) -> Views:
    return load_cameras_json_views(images, path, **kw)  # pinhole: nothing to undistort


# The registry of camera files: a new format is one loader + one reader here and a case in
# detect_cameras_format. The CLI (reconstruct, render), the dataset readers and the evaluation
# all come through it.
CAMERA_FORMATS: dict[str, CameraFormat] = {
    "colmap": CameraFormat("colmap", _colmap_views, _colmap_cameras),
    "nerfstudio": CameraFormat("nerfstudio", _nerfstudio_views, _nerfstudio_cameras),
    "cameras_json": CameraFormat("cameras_json", _cameras_json_views, _cameras_json_cameras),
}


def load_cameras_file(path: str | Path) -> tuple[Cameras, list[str]]:
    """Cameras and view names of any camera file of :data:`CAMERA_FORMATS`, without images."""
    p = Path(path)
    return CAMERA_FORMATS[detect_cameras_format(p)].read_cameras(p)


def write_colmap_scene(views: Views, root: str | Path, *, binary: bool = True, ext: str = "png") -> Path:
    """Write ``views`` as ``root/images/*`` + ``root/sparse/0`` (PINHOLE), the layout COLMAP and
    3DGS use; returns ``root``. For tests and demos."""

    root = Path(root)
    names = [f"{i:05d}.{ext}" for i in range(len(views))]
    for i, n in enumerate(names):
        save_image(root / "images" / n, views.images[i])
    colmap_io.write_model(
        colmap_io.cameras_to_model(views.cameras, names), root / "sparse" / "0", binary=binary
    )
    return root


def write_nerfstudio_scene(views: Views, root: str | Path, *, depth: bool = True) -> Path:
    """Write ``views`` as ``root/images/*.png`` + ``root/transforms.json`` (depth as 16-bit mm
    PNGs in ``root/depth`` when present); returns the transforms.json path."""

    root = Path(root)
    names = [f"images/frame_{i:05d}.png" for i in range(len(views))]
    extra = None
    for i, n in enumerate(names):
        save_image(root / n, views.images[i])
    if depth and views.depths is not None:
        extra = []
        for i in range(len(views)):
            save_depth_png(root / "depth" / f"frame_{i:05d}.png", views.depths[i], 1000.0)
            extra.append({"depth_file_path": f"depth/frame_{i:05d}.png"})
    ns_io.write_transforms(root / "transforms.json", views.cameras, names, frame_extra=extra)
    return root / "transforms.json"


def apply_masks(views: Views, masks_dir: str | Path | None = None,
                mask_color: tuple[float, float, float] | None = None, *, tolerance: float = 8 / 255) -> Views:
    """``views`` with the user's masks (``reconstruct --masks`` / ``--mask-color``): per view a bool
    (H, W) map of the pixels to keep, AND-ed with any masks the views already carry.

    masks_dir: one PNG per image, the image's name with ``.png`` (``a.jpg`` -> ``DIR/a.png``,
    sub-folders kept), at the image's size; white (grey level > 0.5) keeps a pixel, black drops it.
    mask_color: a constant background in [0, 1] RGB: pixels within ``tolerance`` of it in every
    channel are dropped. Every view must keep some pixels. Raises :class:`InputError` naming the
    file for a missing, unreadable or wrong-size mask.
    """
    if masks_dir is None and mask_color is None:
        return views
    keep = torch.ones(len(views), views.height, views.width, dtype=torch.bool)
    if masks_dir is not None:
        d = Path(masks_dir)
        if not d.is_dir():
            raise InputError(f"{d}: no such masks folder")
        for i, name in enumerate(views.names):
            p = d / Path(name).with_suffix(".png")
            if not p.is_file():
                raise InputError(f"no mask for {name}: expected {p} (one PNG per image, the image's name)")
            m = load_image(p, background=0.0).mean(0)  # grey level; transparent counts as black
            if tuple(m.shape) != (views.height, views.width):
                raise InputError(f"{p} is {m.shape[1]}x{m.shape[0]} but its image {name} is "
                                 f"{views.width}x{views.height}; masks must have their image's size")
            keep[i] &= m > 0.5
    if mask_color is not None:
        c = torch.as_tensor(mask_color, dtype=views.images.dtype).reshape(1, 3, 1, 1)
        keep &= ~((views.images - c).abs() <= tolerance).all(1)
    if views.masks is not None:
        keep &= views.masks.bool()
    empty = [views.names[i] for i in range(len(views)) if not bool(keep[i].any())]
    if empty:
        raise InputError(f"the masks keep no pixel of {', '.join(empty[:3])}; white in a mask keeps a pixel")
    dropped = [round(float(1 - k.float().mean()), 4) for k in keep]
    meta = {**views.meta, "masked_fraction": dropped}
    return Views(views.images, views.cameras, views.depths, views.names, meta, keep)
