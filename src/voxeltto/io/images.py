"""Robust image reading and writing.

Policy (every loader in VoxelTTO goes through here):

* Output: float32 (3, H, W) in [0, 1].
* Bit depth: 8-bit images divide by 255; 16-bit grayscale (PNG/TIFF "I;16") divides by 65535;
  32-bit integer images by 65535 when their maximum fits 16 bits (Pillow stores 16-bit PNGs
  that way), else by 2**32 - 1; float images are clipped to [0, 1]. 16-bit *colour* PNGs are
  decoded by Pillow at 8-bit precision (Pillow has no 48-bit RGB mode); values stay right.
* Grayscale (L, I;16, I, F, 1) is replicated to three channels; palette (P) and CMYK/YCbCr
  images are converted to RGB.
* Alpha (RGBA, LA, PA, palette transparency) is composited over ``background`` (white by
  default, as NeRF/3DGS pipelines do for synthetic data): ``rgb * a + background * (1 - a)``.
  Pass ``return_alpha=True`` to get the alpha too.
* EXIF orientation is applied (the image is returned as a viewer shows it).
* Errors: a missing file, a non-image, a truncated or corrupt file, or one too large to decode
  raises :class:`~voxeltto.core.errors.InputError` (a ``ValueError``) naming the file. Nothing is
  skipped silently: folder listing ignores only files whose extension is not an image extension
  and hidden files, and
  :func:`load_images` skips unreadable files only with ``skip_unreadable=True`` (and reports them).
* Differing sizes across views (:func:`load_images`, ``size_policy``): "auto" (default) keeps a
  common size as is, resizes to the most common size when every aspect ratio matches it within
  1 %, and otherwise raises naming the odd files; "resize" always resizes to the most common
  size; "center_crop" takes the largest centred crop of the common aspect ratio, then resizes;
  "error" raises on any difference. The per-view transform is returned so intrinsics can follow.
"""

from __future__ import annotations

import re
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from voxeltto.core.errors import InputError, InputNotFoundError, VoxelTTOWarning

from .atomic import atomic_path

__all__ = [
    "IMAGE_EXTENSIONS",
    "load_image",
    "load_images",
    "save_image",
    "load_depth_png",
    "save_depth_png",
    "list_images",
    "natural_key",
    "ImageTransform",
    "resize_depth_nearest",
]

IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".ppm", ".pgm", ".gif"}
SIZE_POLICIES = ("auto", "resize", "center_crop", "error")


def natural_key(s: str) -> list:
    """Sort key so that frame2 < frame10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def list_images(folder: str | Path, *, recursive: bool = False) -> list[Path]:
    """Image files in ``folder`` (by extension, hidden files excluded), naturally sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    it = folder.rglob("*") if recursive else folder.iterdir()
    files = [
        p for p in it if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")
    ]
    return sorted(files, key=lambda p: natural_key(str(p.relative_to(folder))))


def _open(path: Path):
    from PIL import Image, UnidentifiedImageError

    if not path.exists():
        raise InputNotFoundError(f"{path}: image file does not exist")
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(path)
            im.load()  # force decoding now: truncated data fails here, not later
        return im
    except UnidentifiedImageError as e:
        raise InputError(f"{path}: not a readable image (unknown or corrupt format); pass only image "
                         "files (.png, .jpg, .tif, ...), or move the others away") from e
    except PermissionError as e:
        raise InputError(f"{path}: cannot read the image file (permission denied)") from e
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise InputError(f"{path}: image too large to decode safely ({e})") from e
    except (OSError, SyntaxError, ValueError, EOFError, IndexError, TypeError) as e:
        # Pillow signals truncated/corrupt data with OSError ("image file is truncated"), SyntaxError
        # (broken headers) and a few others depending on the codec
        raise InputError(f"{path}: corrupt or truncated image ({type(e).__name__}: {e})") from e


def _to_array(im, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W, 3) float32 [0, 1] colour and (H, W) alpha or None."""
    from PIL import ImageOps

    try:
        im = ImageOps.exif_transpose(im)
    except Exception as e:  # a broken EXIF block must not be fatal... but must not be silent either
        warnings.warn(f"{path}: ignoring unreadable EXIF orientation ({e})", VoxelTTOWarning, stacklevel=3)
    mode = im.mode
    alpha = None
    if mode == "P" or mode == "PA":
        im = im.convert("RGBA")
        mode = "RGBA"
    elif mode in ("CMYK", "YCbCr", "LAB", "HSV"):
        im = im.convert("RGB")
        mode = "RGB"
    elif mode == "1":
        im = im.convert("L")
        mode = "L"
    if mode in ("RGBA", "LA", "RGBa", "La"):
        base = "RGB" if mode.startswith("RGB") else "L"
        arr = np.asarray(im.convert("RGBA" if base == "RGB" else "LA"), dtype=np.float32) / 255.0
        alpha = arr[..., -1]
        col = arr[..., :-1]
    elif mode == "RGB":
        col = np.asarray(im, dtype=np.float32) / 255.0
    elif mode == "L":
        col = np.asarray(im, dtype=np.float32)[..., None] / 255.0
    elif mode.startswith("I;16") or mode == "I":
        a = np.asarray(im).astype(np.float64)
        if mode.startswith("I;16") or (a.size and a.max() <= 65535 and a.min() >= 0):
            col = (a / 65535.0).astype(np.float32)[..., None]
        else:
            col = (a / 4294967295.0).clip(0, 1).astype(np.float32)[..., None]
    elif mode == "F":
        col = np.asarray(im, dtype=np.float32).clip(0.0, 1.0)[..., None]
    else:
        try:
            col = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
        except Exception as e:
            raise InputError(f"{path}: unsupported image mode {mode!r}") from e
    if col.ndim != 3 or col.shape[0] == 0 or col.shape[1] == 0:
        raise InputError(f"{path}: decoded to an empty or malformed array {col.shape}")
    if col.shape[-1] == 1:
        col = np.repeat(col, 3, axis=-1)
    if not np.isfinite(col).all():
        raise InputError(f"{path}: image holds non-finite values")
    return np.ascontiguousarray(col), alpha


def load_image(
    path: str | Path, *, background: float | tuple[float, float, float] = 1.0, return_alpha: bool = False
) -> Tensor | tuple[Tensor, Tensor | None]:
    """One image as float32 (3, H, W) in [0, 1] (see the module policy); alpha (H, W) on request."""
    path = Path(path)
    col, alpha = _to_array(_open(path), path)
    img = torch.from_numpy(col).permute(2, 0, 1).contiguous()
    a = None
    if alpha is not None:
        a = torch.from_numpy(np.ascontiguousarray(alpha))
        bg = torch.as_tensor(background, dtype=torch.float32).reshape(-1, 1, 1)
        img = img * a + bg * (1.0 - a)
    return (img, a) if return_alpha else img


@dataclass
class ImageTransform:
    """How one loaded image was mapped to the common size: crop (top, left, h, w) of the original
    (orig_h, orig_w), then resize to (height, width)."""

    orig_h: int
    orig_w: int
    top: int
    left: int
    crop_h: int
    crop_w: int
    height: int
    width: int


def _resize(img: Tensor, h: int, w: int) -> Tensor:
    if tuple(img.shape[-2:]) == (h, w):
        return img
    shrink = h < img.shape[-2] or w < img.shape[-1]
    return F.interpolate(img[None], size=(h, w), mode="bilinear", align_corners=False, antialias=shrink)[
        0
    ].clamp_(0, 1)


def load_images(
    paths: list[str | Path],
    *,
    size_policy: str = "auto",
    size: tuple[int, int] | None = None,
    background: float | tuple[float, float, float] = 1.0,
    skip_unreadable: bool = False,
    progress: bool = False,
) -> tuple[Tensor, list[ImageTransform], list[Path], list[str]]:
    """Several images at one size: (images (N, 3, H, W), per-image transforms, loaded paths, errors).

    ``size`` (h, w) forces the common size (default: the most common size). ``errors`` lists
    the files skipped with ``skip_unreadable=True`` (with the reason); otherwise the first
    unreadable file raises.
    """
    if size_policy not in SIZE_POLICIES:
        raise InputError(f"size_policy must be one of {SIZE_POLICIES}, got {size_policy!r}")
    if not paths:
        raise InputError("no image files given")
    imgs, ok_paths, errors = [], [], []
    it = paths
    if progress:
        from tqdm import tqdm

        it = tqdm(paths, desc="loading images", unit="img")
    for p in it:
        try:
            imgs.append(load_image(p, background=background))
            ok_paths.append(Path(p))
        except ValueError as e:
            if not skip_unreadable:
                raise
            errors.append(str(e))
    if not imgs:
        raise InputError("none of the images could be read: " + "; ".join(errors[:3]))
    out, tfs = fit_to_size(imgs, [str(p) for p in ok_paths], size_policy=size_policy, size=size)
    return out, tfs, ok_paths, errors


def fit_to_size(
    imgs: list[Tensor], names: list[str], *, size_policy: str = "auto", size: tuple[int, int] | None = None
) -> tuple[Tensor, list[ImageTransform]]:
    """Bring (C, H, W) images of possibly different sizes to one size by ``size_policy``
    (module docstring); returns the stacked images and each one's :class:`ImageTransform`."""
    if size_policy not in SIZE_POLICIES:
        raise InputError(f"size_policy must be one of {SIZE_POLICIES}, got {size_policy!r}")
    sizes = [tuple(im.shape[-2:]) for im in imgs]
    common = tuple(size) if size is not None else Counter(sizes).most_common(1)[0][0]
    H, W = int(common[0]), int(common[1])
    odd = [(p, s) for p, s in zip(names, sizes) if s != (H, W)]
    policy = size_policy
    listing = lambda items: ", ".join(f"{p} ({s[0]}x{s[1]})" for p, s in items[:5])  # noqa: E731
    if odd and policy == "error":
        raise InputError(f"images differ in size from {H}x{W}: {listing(odd)}")
    if odd and policy == "auto":
        bad = [(p, s) for p, s in odd if abs((s[1] / s[0]) / (W / H) - 1.0) > 0.01]
        if bad:
            raise InputError(
                f"images have different aspect ratios than {H}x{W}: {listing(bad)}; crop them to one "
                "aspect ratio first", param="size_policy", value="center_crop",
                why="(or 'resize') to accept that")
        policy = "resize"
    out, tfs = [], []
    for im in imgs:
        h, w = im.shape[-2:]
        top, left, ch, cw = 0, 0, h, w
        if policy == "center_crop" and (h, w) != (H, W):
            if h * W > w * H:
                ch = max(1, round(w * H / W))
            else:
                cw = max(1, round(h * W / H))
            top, left = (h - ch) // 2, (w - cw) // 2
            im = im[..., top : top + ch, left : left + cw]
        out.append(_resize(im, H, W))
        tfs.append(ImageTransform(h, w, top, left, ch, cw, H, W))
    return torch.stack(out), tfs


def transform_K(K: Tensor, tf: ImageTransform) -> Tensor:
    """Intrinsics (3, 3) of the original image mapped through ``tf`` (crop, then resize), as
    :meth:`Cameras.crop` and :meth:`Cameras.resize` do."""
    K = K.clone()
    K[0, 2] -= tf.left
    K[1, 2] -= tf.top
    S = torch.diag(torch.tensor([tf.width / tf.crop_w, tf.height / tf.crop_h, 1.0], dtype=K.dtype))
    return S @ K


def resize_depth_nearest(depth: Tensor, height: int, width: int) -> Tensor:
    """(N, H, W) -> (N, height, width) by nearest pixel centre.

    Depth must not be interpolated across edges (that invents floating points), so each output
    pixel centre takes the input pixel it falls into; invalid (0) stays invalid.
    """
    n, h, w = depth.shape
    ys = ((torch.arange(height, dtype=torch.float64) + 0.5) * (h / height)).floor().long().clamp_(0, h - 1)
    xs = ((torch.arange(width, dtype=torch.float64) + 0.5) * (w / width)).floor().long().clamp_(0, w - 1)
    return depth[:, ys.to(depth.device)][:, :, xs.to(depth.device)]


def transform_map(x: Tensor, tf: ImageTransform) -> Tensor:
    """A per-pixel map (H, W) (depth, mask) through ``tf`` with nearest pixel centres."""
    x = x[tf.top : tf.top + tf.crop_h, tf.left : tf.left + tf.crop_w]
    return resize_depth_nearest(x[None], tf.height, tf.width)[0]


def _to_uint(img: Tensor, bits: int) -> np.ndarray:
    if img.dim() != 3 or img.shape[0] not in (1, 3, 4):
        raise ValueError(f"image must be (C, H, W) with C in 1, 3, 4, got {tuple(img.shape)}")
    m = (1 << bits) - 1
    a = (
        (img.detach().float().clamp(0, 1) * m)
        .round()
        .cpu()
        .numpy()
        .astype(np.uint16 if bits == 16 else np.uint8)
    )
    return np.ascontiguousarray(np.moveaxis(a, 0, -1))


def save_image(path: str | Path, img: Tensor, *, quality: int = 95, bits: int = 8) -> None:
    """Write (C, H, W) [0, 1] atomically; format from the extension. ``bits=16`` only for 1-channel PNG."""
    from PIL import Image

    path = Path(path)
    fmt = {
        ".png": "PNG",
        ".jpg": "JPEG",
        ".jpeg": "JPEG",
        ".tif": "TIFF",
        ".tiff": "TIFF",
        ".bmp": "BMP",
        ".webp": "WEBP",
    }.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(f"{path}: unsupported image extension {path.suffix!r}")
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    a = _to_uint(img, bits)
    if bits == 16:
        if a.shape[-1] != 1 or fmt not in ("PNG", "TIFF"):
            raise ValueError("16-bit output is supported for single-channel PNG/TIFF only")
        pil = Image.fromarray(a[..., 0])
    else:
        pil = Image.fromarray(a[..., 0] if a.shape[-1] == 1 else a)
    kw = {"quality": quality} if fmt in ("JPEG", "WEBP") else {}
    with atomic_path(path) as tmp:
        pil.save(tmp, format=fmt, **kw)


def load_depth_png(path: str | Path, scale: float) -> Tensor:
    """A 16-bit depth PNG as float32 (H, W) metres: value / ``scale`` (0 stays 0 = invalid)."""
    path = Path(path)
    im = _open(path)
    if not (im.mode.startswith("I;16") or im.mode in ("I", "L")):
        raise InputError(f"{path}: depth PNG must be single-channel 16-bit, got mode {im.mode!r}")
    a = np.asarray(im).astype(np.float64)
    return torch.from_numpy((a / float(scale)).astype(np.float32))


def save_depth_png(path: str | Path, depth: Tensor, scale: float) -> None:
    """Write depth (H, W) metres as a 16-bit PNG of round(depth * scale) (atomic)."""
    from PIL import Image

    d = depth.detach().double().cpu().numpy() * float(scale)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    if (d > 65535.5).any() or (d < 0).any() or not np.isfinite(d).all():
        raise ValueError(f"depth * scale must lie in [0, 65535] to fit 16 bits (scale {scale})")
    with atomic_path(path) as tmp:
        Image.fromarray(np.round(d).astype(np.uint16)).save(tmp, format="PNG")
