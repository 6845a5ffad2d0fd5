"""COLMAP cameras as ours: pixel intrinsics, the distortion models, undistortion, and
:class:`~voxeltto.core.Cameras` to and from a :class:`~.model.ColmapModel`."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from voxeltto.core import Cameras
from voxeltto.core.errors import InputError
from voxeltto.core.geometry import make_w2c, quat_to_rotmat, rotmat_to_quat

from ..images import natural_key
from .model import PINHOLE_MODELS, UNDISTORTABLE, ColmapCamera, ColmapImage, ColmapModel, ColmapPoints


def colmap_K(cam: ColmapCamera) -> np.ndarray:
    """(3, 3) pixel intrinsics (float64) of any non-fisheye model (distortion not included)."""
    p = cam.params
    if cam.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif cam.model in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
    else:
        raise InputError(
            f"COLMAP camera {cam.id}: model {cam.model} is not supported (fisheye/FOV models "
            f"need a dedicated undistortion; supported: {PINHOLE_MODELS + UNDISTORTABLE})"
        )
    if fx <= 0 or fy <= 0:
        raise InputError(f"COLMAP camera {cam.id}: focal lengths must be positive")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def dist_coeffs(cam: ColmapCamera) -> dict[str, float]:
    p = cam.params
    if cam.model in PINHOLE_MODELS:
        return {}
    if cam.model == "SIMPLE_RADIAL":
        return {"k1": p[3]}
    if cam.model == "RADIAL":
        return {"k1": p[3], "k2": p[4]}
    if cam.model == "OPENCV":
        return dict(zip(("k1", "k2", "p1", "p2"), p[4:8]))
    if cam.model == "FULL_OPENCV":
        return dict(zip(("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), p[4:12]))
    colmap_K(cam)  # raises the refusal
    return {}


def distort_normalized(xy: Tensor, dist: dict[str, float]) -> Tensor:
    """Apply the OpenCV (FULL_OPENCV superset) distortion to normalised coordinates (..., 2)."""
    g = lambda k: float(dist.get(k, 0.0))  # noqa: E731
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    num = 1 + r2 * (g("k1") + r2 * (g("k2") + r2 * g("k3")))
    den = 1 + r2 * (g("k4") + r2 * (g("k5") + r2 * g("k6")))
    rad = num / den
    p1, p2 = g("p1"), g("p2")
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return torch.stack([xd, yd], -1)


def undistort_normalized(xy_d: Tensor, dist: dict[str, float], iters: int = 50) -> Tensor:
    """Invert :func:`distort_normalized` by fixed-point iteration (as OpenCV does)."""
    xy = xy_d.clone()
    for _ in range(iters):
        err = distort_normalized(xy, dist) - xy_d
        xy = xy - err
    return xy


def undistort_image(image: Tensor, K: np.ndarray | Tensor, dist: dict[str, float]) -> tuple[Tensor, Tensor]:
    """Resample a distorted image (C, H, W) into the pinhole camera with the same K and size.

    Returns (image, valid (H, W) bool): pixels whose source falls outside the input are 0 and
    invalid. Pixel centres at +0.5 on both sides.
    """
    C, H, W = image.shape
    K = torch.as_tensor(K, dtype=torch.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ys = torch.arange(H, dtype=torch.float64) + 0.5
    xs = torch.arange(W, dtype=torch.float64) + 0.5
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    xy = torch.stack([(gx - cx) / fx, (gy - cy) / fy], -1)
    xyd = distort_normalized(xy, dist)
    u, v = xyd[..., 0] * fx + cx, xyd[..., 1] * fy + cy
    grid = torch.stack([2 * u / W - 1, 2 * v / H - 1], -1).to(image.dtype)
    out = F.grid_sample(image[None], grid[None], mode="bilinear", padding_mode="zeros", align_corners=False)[
        0
    ]
    valid = (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
    return out * valid.to(out.dtype), valid


def model_to_cameras(
    model: ColmapModel, names: list[str] | None = None
) -> tuple[Cameras, list[str], list[dict]]:
    """Our cameras for the images (sorted by name, or in ``names`` order), their names and each
    view's distortion coefficients ({} for pinhole). All images must share one size."""
    ims = {im.name: im for im in model.images.values()}
    if names is None:
        names = sorted(ims, key=natural_key)
    missing = [n for n in names if n not in ims]
    if missing:
        raise InputError(f"COLMAP model has no image(s) {missing[:5]}")
    if not names:
        raise InputError("COLMAP model has no images")
    cams = [model.cameras[ims[n].camera_id] for n in names]
    sizes = {(c.height, c.width) for c in cams}
    if len(sizes) > 1:
        raise InputError(f"COLMAP images use cameras of different sizes {sorted(sizes)}; load them in groups")
    K = torch.from_numpy(np.stack([colmap_K(c) for c in cams]))
    q = torch.from_numpy(np.stack([ims[n].qvec for n in names]))
    t = torch.from_numpy(np.stack([ims[n].tvec for n in names]))
    w2c = make_w2c(quat_to_rotmat(q), t)
    h, w = sizes.pop()
    return Cameras(w2c, K, h, w), list(names), [dist_coeffs(c) for c in cams]


def cameras_to_model(
    cameras: Cameras, names: list[str], *, shared_intrinsics: bool = False, points: ColmapPoints | None = None
) -> ColmapModel:
    """A COLMAP model (PINHOLE cameras) of our cameras; image ids 1..N in order."""
    if len(names) != len(cameras):
        raise ValueError(f"{len(cameras)} cameras but {len(names)} names")
    K = cameras.K.detach().double().cpu().numpy()
    w2c = cameras.w2c.detach().double().cpu()
    q = rotmat_to_quat(w2c[:, :3, :3]).numpy()
    t = w2c[:, :3, 3].numpy()
    cams, ims = {}, {}
    for i, name in enumerate(names):
        cid = 1 if shared_intrinsics else i + 1
        if cid not in cams:
            cams[cid] = ColmapCamera(
                cid,
                "PINHOLE",
                cameras.width,
                cameras.height,
                [K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]],
            )
        ims[i + 1] = ColmapImage(i + 1, q[i], t[i], cid, name)
    return ColmapModel(cams, ims, points if points is not None else ColmapPoints.empty())
