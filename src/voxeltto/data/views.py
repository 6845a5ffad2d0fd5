"""`Views`: a set of posed images (plus optional depth and masks), the unit every data path returns.

Image-space edits (select, resize, crop, centre-crop-resize) keep intrinsics consistent through
:meth:`Cameras.resize` / :meth:`Cameras.crop`, so a pixel's ray is the same before and after.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from voxeltto.core import Cameras
from voxeltto.core.errors import InputError, InputNotFoundError
from voxeltto.io.atomic import atomic_path
from voxeltto.io.images import resize_depth_nearest

__all__ = ["Views", "resize_depth_nearest"]  # resize_depth_nearest lives in voxeltto.io.images


@dataclass
class Views:
    """N posed views sharing one image size.

    images: (N, 3, H, W) float32 in [0, 1]; cameras: :class:`Cameras` (OpenCV, w2c, pixel K);
    depths: (N, H, W) camera z, 0 = invalid, or None; names: one per view;
    masks: (N, H, W) bool foreground/valid masks (DTU), or None; meta: free-form dict
    (dataset name, scene id, source paths, depth scale...).
    """

    images: Tensor
    cameras: Cameras
    depths: Tensor | None = None
    names: list[str] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    masks: Tensor | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.images, Tensor) or self.images.dim() != 4 or self.images.shape[1] != 3:
            shape = tuple(self.images.shape) if isinstance(self.images, Tensor) else type(self.images)
            raise ValueError(f"images must be (N, 3, H, W), got {shape}")
        n, _, h, w = self.images.shape
        if not isinstance(self.cameras, Cameras):
            raise ValueError(f"cameras must be a Cameras, got {type(self.cameras).__name__}")
        if len(self.cameras) != n:
            raise ValueError(f"{n} images but {len(self.cameras)} cameras")
        if (self.cameras.height, self.cameras.width) != (h, w):
            raise ValueError(f"images are {h}x{w} but cameras are {self.cameras.height}x{self.cameras.width}")
        for name in ("depths", "masks"):
            x = getattr(self, name)
            if x is not None and tuple(x.shape) != (n, h, w):
                raise ValueError(f"{name} must be ({n}, {h}, {w}), got {tuple(x.shape)}")
        if self.names is None:
            self.names = [f"{i:05d}" for i in range(n)]
        self.names = [str(s) for s in self.names]
        if len(self.names) != n:
            raise ValueError(f"{n} images but {len(self.names)} names")

    # -- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.images.shape[0]

    @property
    def height(self) -> int:
        return self.images.shape[2]

    @property
    def width(self) -> int:
        return self.images.shape[3]

    def select(self, idx) -> Views:
        """The views at ``idx`` (int, list/tensor of ints, or slice), in that order."""
        if isinstance(idx, int):
            idx = [idx]
        if isinstance(idx, slice):
            idx = list(range(len(self)))[idx]
        idx = [int(i) for i in (idx.tolist() if isinstance(idx, Tensor) else idx)]
        for i in idx:
            if not -len(self) <= i < len(self):
                raise ValueError(f"view index {i} out of range for {len(self)} views")
        return Views(
            self.images[idx],
            self.cameras[idx],
            None if self.depths is None else self.depths[idx],
            [self.names[i] for i in idx],
            dict(self.meta),
            None if self.masks is None else self.masks[idx],
        )

    def to(self, device=None) -> Views:
        return Views(
            self.images.to(device),
            self.cameras.to(device),
            None if self.depths is None else self.depths.to(device),
            list(self.names),
            dict(self.meta),
            None if self.masks is None else self.masks.to(device),
        )

    @staticmethod
    def cat(views: list[Views]) -> Views:
        if not views:
            raise ValueError("cannot concatenate an empty list of views")
        has_d = [v.depths is not None for v in views]
        has_m = [v.masks is not None for v in views]
        return Views(
            torch.cat([v.images for v in views]),
            Cameras.cat([v.cameras for v in views]),
            torch.cat([v.depths for v in views]) if all(has_d) else None,
            sum((v.names for v in views), []),
            dict(views[0].meta),
            torch.cat([v.masks for v in views]) if all(has_m) else None,
        )

    # -- image-space edits -------------------------------------------------------------------------
    def resize(self, height: int, width: int) -> Views:
        """Whole images rescaled to ``height`` x ``width``.

        Images: bilinear with antialiasing when shrinking; depth and masks: nearest pixel centre.
        """
        if height <= 0 or width <= 0:
            raise ValueError(f"resize target must be positive, got {height}x{width}")
        if (height, width) == (self.height, self.width):
            return self.select(list(range(len(self))))
        shrink = height < self.height or width < self.width
        img = F.interpolate(
            self.images, size=(height, width), mode="bilinear", align_corners=False, antialias=shrink
        ).clamp_(0.0, 1.0)
        dep = None if self.depths is None else resize_depth_nearest(self.depths, height, width)
        msk = None if self.masks is None else resize_depth_nearest(self.masks, height, width)
        return Views(img, self.cameras.resize(height, width), dep, list(self.names), dict(self.meta), msk)

    def crop(self, top: int, left: int, height: int, width: int) -> Views:
        """The window [top, top+height) x [left, left+width) of every view."""
        cams = self.cameras.crop(top, left, height, width)  # validates the window
        sl = (slice(None), slice(top, top + height), slice(left, left + width))
        return Views(
            self.images[:, :, top : top + height, left : left + width],
            cams,
            None if self.depths is None else self.depths[sl],
            list(self.names),
            dict(self.meta),
            None if self.masks is None else self.masks[sl],
        )

    def center_crop_resize(self, height: int, width: int) -> Views:
        """Largest centred crop with the target aspect ratio, then resized to ``height`` x ``width``."""
        if height <= 0 or width <= 0:
            raise ValueError(f"target size must be positive, got {height}x{width}")
        h, w = self.height, self.width
        if h * width > w * height:  # too tall: crop rows
            ch, cw = max(1, round(w * height / width)), w
        else:
            ch, cw = h, max(1, round(h * width / height))
        top, left = (h - ch) // 2, (w - cw) // 2
        return self.crop(top, left, ch, cw).resize(height, width)

    # -- disk cache ----------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write to one safetensors file (atomic); names and meta go in its JSON header."""
        from safetensors.torch import save_file

        tensors = {
            "images": self.images.contiguous(),
            "w2c": self.cameras.w2c.contiguous(),
            "K": self.cameras.K.contiguous(),
        }
        if self.depths is not None:
            tensors["depths"] = self.depths.contiguous()
        if self.masks is not None:
            tensors["masks"] = self.masks.to(torch.uint8).contiguous()
        header = {
            "names": json.dumps(self.names),
            "meta": json.dumps(self.meta, default=str),
            "size": json.dumps([self.height, self.width]),
        }
        with atomic_path(path) as tmp:
            save_file({k: v.cpu() for k, v in tensors.items()}, str(tmp), metadata=header)

    @staticmethod
    def load(path: str | Path) -> Views:
        from safetensors import safe_open

        path = Path(path)
        if not path.is_file():
            raise InputNotFoundError(f"no views file at {path}")
        try:
            with safe_open(str(path), framework="pt") as f:
                header = f.metadata() or {}
                t = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no iter)
            h, w = json.loads(header["size"])
            cams = Cameras(t["w2c"], t["K"], h, w)
            masks = t["masks"].bool() if "masks" in t else None
            return Views(
                t["images"],
                cams,
                t.get("depths"),
                json.loads(header["names"]),
                json.loads(header["meta"]),
                masks,
            )
        except (KeyError, json.JSONDecodeError, OSError) as e:
            raise InputError(f"{path}: not a valid VoxelTTO views file ({e})") from e
        except Exception as e:  # safetensors raises its own error types on corrupt headers
            if isinstance(e, ValueError):
                raise InputError(f"{path}: not a valid VoxelTTO views file ({e})") from e
            raise InputError(f"{path}: not a valid VoxelTTO views file ({type(e).__name__}: {e})") from e
