"""The batched camera type used by every stage.

Convention: OpenCV axes (x right, y down, z forward), world-to-camera 4x4 extrinsics, pixel
intrinsics with the centre of pixel (x, y) at (x + 0.5, y + 0.5), one image size per set.
Other conventions (OpenGL/nerfstudio, COLMAP, DA3's pose encoding) are converted here, at the
edges, and nowhere else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .geometry import (
    affine_inverse,
    camera_centers,
    check_finite,
    check_shape,
    make_w2c,
    quat_to_rotmat,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    rotmat_to_quat,
)

__all__ = ["Cameras", "OPENGL_TO_OPENCV", "intrinsics_matrix", "look_at_w2c"]

# diag(1, -1, -1): flips y and z between OpenGL (x right, y up, z back) and OpenCV camera axes.
OPENGL_TO_OPENCV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))


def look_at_w2c(eye: Tensor, target: Tensor, up: Tensor | None = None,
                roll: Tensor | float | None = None) -> Tensor:
    """OpenCV world-to-camera of cameras at ``eye`` looking at ``target``, computed in float64:
    (N, 4, 4) for (N, 3) points, (4, 4) for (3,) points.

    The camera's z axis points from ``eye`` to ``target``; its x axis (image right) is
    z x ``up`` normalised and its y axis (image down) z x x, so image y points away from ``up``
    (the world's up, default +y; (3,) or (N, 3)). ``roll`` (radians, a float or (N,)) then turns the
    camera about z, x towards y. A view along ``up`` has no such frame: ValueError.
    """
    single = eye.dim() == 1
    eye = torch.as_tensor(eye).to(torch.float64).reshape(-1, 3)
    target = torch.as_tensor(target).to(torch.float64).reshape(-1, 3).expand_as(eye)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64) if up is None else up.to(torch.float64)
    f = target - eye
    f = f / f.norm(dim=-1, keepdim=True)
    r = torch.linalg.cross(f, up.expand_as(f), dim=-1)
    if bool((r.norm(dim=-1) < 1e-8).any()):
        raise ValueError("look-at direction is parallel to the up vector")
    r = r / r.norm(dim=-1, keepdim=True)
    d = torch.linalg.cross(f, r, dim=-1)  # image-down axis
    if roll is not None:
        roll = torch.as_tensor(roll, dtype=torch.float64).reshape(-1)
        c, s = torch.cos(roll)[:, None], torch.sin(roll)[:, None]
        r, d = c * r + s * d, -s * r + c * d
    R_c2w = torch.stack([r, d, f], dim=-1)
    w2c = torch.eye(4, dtype=torch.float64).repeat(eye.shape[0], 1, 1)
    w2c[:, :3, :3] = R_c2w.transpose(1, 2)
    w2c[:, :3, 3] = -(R_c2w.transpose(1, 2) @ eye[..., None])[..., 0]
    return w2c[0] if single else w2c


def intrinsics_matrix(fx: Tensor, fy: Tensor, cx: Tensor, cy: Tensor) -> Tensor:
    """(..., 3, 3) pixel intrinsics from broadcastable focal lengths and principal point."""
    fx, fy, cx, cy = torch.broadcast_tensors(*(torch.as_tensor(v) for v in (fx, fy, cx, cy)))
    K = torch.zeros(fx.shape + (3, 3), dtype=fx.dtype, device=fx.device)
    K[..., 0, 0] = fx
    K[..., 1, 1] = fy
    K[..., 0, 2] = cx
    K[..., 1, 2] = cy
    K[..., 2, 2] = 1.0
    return K


@dataclass
class Cameras:
    """N pinhole cameras sharing one image size.

    w2c: (N, 4, 4) world-to-camera, OpenCV axes; K: (N, 3, 3) pixel intrinsics;
    height, width: image size in pixels.
    """

    w2c: Tensor
    K: Tensor
    height: int
    width: int

    def __post_init__(self) -> None:
        check_shape("w2c", self.w2c, None, 4, 4)
        check_shape("K", self.K, None, 3, 3)
        if self.w2c.dim() != 3 or self.K.dim() != 3:
            raise ValueError(
                f"Cameras expects w2c (N, 4, 4) and K (N, 3, 3), got {tuple(self.w2c.shape)} and "
                f"{tuple(self.K.shape)}"
            )
        if self.w2c.shape[0] != self.K.shape[0]:
            raise ValueError(f"w2c has {self.w2c.shape[0]} views but K has {self.K.shape[0]}")
        check_finite("w2c", self.w2c)
        check_finite("K", self.K)
        if int(self.height) <= 0 or int(self.width) <= 0:
            raise ValueError(f"image size must be positive, got height={self.height} width={self.width}")
        self.height, self.width = int(self.height), int(self.width)
        if bool((self.K[:, 0, 0] <= 0).any()) or bool((self.K[:, 1, 1] <= 0).any()):
            raise ValueError("focal lengths must be positive (K[0,0] and K[1,1] > 0)")

    # -- basic access ------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.w2c.shape[0]

    def __getitem__(self, idx) -> Cameras:
        if isinstance(idx, int):
            idx = [idx]
        return Cameras(self.w2c[idx], self.K[idx], self.height, self.width)

    @property
    def device(self) -> torch.device:
        return self.w2c.device

    @property
    def dtype(self) -> torch.dtype:
        return self.w2c.dtype

    def to(self, device=None, dtype=None) -> Cameras:
        return Cameras(self.w2c.to(device=device, dtype=dtype), self.K.to(device=device, dtype=dtype),
                       self.height, self.width)

    @staticmethod
    def cat(cams: list[Cameras]) -> Cameras:
        if not cams:
            raise ValueError("cannot concatenate an empty list of cameras")
        if any((c.height, c.width) != (cams[0].height, cams[0].width) for c in cams):
            raise ValueError("cameras to concatenate must share one image size")
        return Cameras(torch.cat([c.w2c for c in cams]), torch.cat([c.K for c in cams]),
                       cams[0].height, cams[0].width)

    @property
    def R(self) -> Tensor:
        """(N, 3, 3) world-to-camera rotation."""
        return self.w2c[:, :3, :3]

    @property
    def t(self) -> Tensor:
        """(N, 3) world-to-camera translation."""
        return self.w2c[:, :3, 3]

    @property
    def c2w(self) -> Tensor:
        """(N, 4, 4) camera-to-world."""
        return affine_inverse(self.w2c)

    @property
    def centers(self) -> Tensor:
        """(N, 3) camera centres in world space."""
        return camera_centers(self.w2c)

    @property
    def fx(self) -> Tensor:
        return self.K[:, 0, 0]

    @property
    def fy(self) -> Tensor:
        return self.K[:, 1, 1]

    @property
    def cx(self) -> Tensor:
        return self.K[:, 0, 2]

    @property
    def cy(self) -> Tensor:
        return self.K[:, 1, 2]

    # -- rays and projection -------------------------------------------------------------------
    def pixel_grid(self) -> Tensor:
        """(H, W, 2) pixel-centre coordinates (x + 0.5, y + 0.5)."""
        ys = torch.arange(self.height, dtype=self.dtype, device=self.device) + 0.5
        xs = torch.arange(self.width, dtype=self.dtype, device=self.device) + 0.5
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.stack([gx, gy], dim=-1)

    def camera_dirs(self, pixels: Tensor | None = None, *, normalize: bool = True) -> Tensor:
        """Camera-space ray directions through ``pixels`` (N, ..., 2) or every pixel centre.

        Returns (N, H, W, 3) (or (N, ..., 3)); unit length when ``normalize``, else z = 1.
        """
        if pixels is None:
            pixels = self.pixel_grid().expand(len(self), -1, -1, -1)
        shape = pixels.shape[1:-1]
        p = pixels.reshape(len(self), -1, 2)
        x = (p[..., 0] - self.cx[:, None]) / self.fx[:, None]
        y = (p[..., 1] - self.cy[:, None]) / self.fy[:, None]
        d = torch.stack([x, y, torch.ones_like(x)], dim=-1)
        if normalize:
            d = d / d.norm(dim=-1, keepdim=True)
        return d.reshape((len(self),) + tuple(shape) + (3,))

    def rays(self, pixels: Tensor | None = None, *, normalize: bool = True) -> tuple[Tensor, Tensor]:
        """World-space ray origins and directions, each (N, H, W, 3) (or (N, ..., 3))."""
        d_cam = self.camera_dirs(pixels, normalize=normalize)
        c2w = self.c2w
        shape = d_cam.shape
        d = torch.einsum("nij,npj->npi", c2w[:, :3, :3], d_cam.reshape(len(self), -1, 3)).reshape(shape)
        o = c2w[:, :3, 3].reshape((len(self),) + (1,) * (len(shape) - 2) + (3,)).expand(shape)
        return o, d

    def world_to_camera(self, points: Tensor) -> Tensor:
        """points: (P, 3) shared or (N, P, 3) per view -> camera-space (N, P, 3)."""
        if points.dim() == 2:
            points = points.expand(len(self), -1, -1)
        return torch.einsum("nij,npj->npi", self.R, points) + self.t[:, None]

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Pixel coordinates (N, P, 2) and camera z (N, P) of world points (P, 3) or (N, P, 3).

        Points at z <= 0 get non-finite-free but meaningless pixels; mask them with z > 0.
        """
        pc = self.world_to_camera(points)
        z = pc[..., 2]
        zs = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
        u = self.fx[:, None] * pc[..., 0] / zs + self.cx[:, None]
        v = self.fy[:, None] * pc[..., 1] / zs + self.cy[:, None]
        return torch.stack([u, v], dim=-1), z

    # -- image-space edits -----------------------------------------------------------------------
    def resize(self, height: int, width: int) -> Cameras:
        """Cameras of the same views imaged at ``height`` x ``width`` (full image rescaled)."""
        sx = width / self.width
        sy = height / self.height
        S = torch.diag(torch.tensor([sx, sy, 1.0], dtype=self.dtype, device=self.device))
        return Cameras(self.w2c.clone(), S @ self.K, height, width)

    def crop(self, top: int, left: int, height: int, width: int) -> Cameras:
        """Cameras of the window [top, top+height) x [left, left+width) of the image."""
        if top < 0 or left < 0 or height <= 0 or width <= 0 or top + height > self.height or \
                left + width > self.width:
            raise ValueError(
                f"crop ({top}, {left}, {height}, {width}) is outside the {self.height}x{self.width} image"
            )
        K = self.K.clone()
        K[:, 0, 2] -= left
        K[:, 1, 2] -= top
        return Cameras(self.w2c.clone(), K, height, width)

    # -- conversions at the edges ------------------------------------------------------------------
    @staticmethod
    def from_c2w(c2w: Tensor, K: Tensor, height: int, width: int) -> Cameras:
        """From OpenCV-axis camera-to-world matrices (N, 4, 4) or (N, 3, 4)."""
        check_finite("c2w", c2w)
        return Cameras(affine_inverse(c2w), K, height, width)

    @staticmethod
    def from_opengl_c2w(c2w_gl: Tensor, K: Tensor, height: int, width: int) -> Cameras:
        """From OpenGL / nerfstudio / Blender camera-to-world (x right, y up, z backward)."""
        check_shape("c2w", c2w_gl, None, None, 4)
        check_finite("c2w", c2w_gl)
        full = torch.zeros(c2w_gl.shape[:-2] + (4, 4), dtype=c2w_gl.dtype, device=c2w_gl.device)
        full[..., : c2w_gl.shape[-2], :] = c2w_gl
        full[..., 3, 3] = 1.0
        c2w = full @ OPENGL_TO_OPENCV.to(full)
        return Cameras(affine_inverse(c2w), K, height, width)

    def to_opengl_c2w(self) -> Tensor:
        """(N, 4, 4) OpenGL / nerfstudio camera-to-world."""
        return self.c2w @ OPENGL_TO_OPENCV.to(self.w2c)

    @staticmethod
    def from_colmap(qvec: Tensor, tvec: Tensor, K: Tensor, height: int, width: int) -> Cameras:
        """From COLMAP images.txt poses: qvec (N, 4) (w, x, y, z) and tvec (N, 3), world-to-camera."""
        check_shape("qvec", qvec, None, 4)
        check_shape("tvec", tvec, None, 3)
        check_finite("tvec", tvec)
        return Cameras(make_w2c(quat_to_rotmat(qvec), tvec), K, height, width)

    def to_colmap(self) -> tuple[Tensor, Tensor]:
        """(qvec (N, 4) wxyz with w >= 0, tvec (N, 3)) as COLMAP writes them."""
        return rotmat_to_quat(self.R), self.t.clone()

    @staticmethod
    def from_da3_pose_encoding(pose_enc: Tensor, height: int, width: int) -> Cameras:
        """From DA3's 9-d encoding ``[t_c2w (3), quat xyzw (4), fov_h, fov_w]`` (N, 9).

        As DA3: f = (size / 2) / tan(fov / 2), principal point at the image centre, the quaternion
        need not be unit.
        """
        check_shape("pose_enc", pose_enc, None, 9)
        check_finite("pose_enc", pose_enc)
        t = pose_enc[..., :3]
        R = quat_to_rotmat(quat_xyzw_to_wxyz(pose_enc[..., 3:7]))
        fov_h, fov_w = pose_enc[..., 7], pose_enc[..., 8]
        if bool((fov_h <= 0).any()) or bool((fov_w <= 0).any()) or bool((fov_h >= math.pi).any()):
            raise ValueError("DA3 pose encoding has a field of view outside (0, pi)")
        fy = (height / 2.0) / torch.tan(fov_h / 2.0)
        fx = (width / 2.0) / torch.tan(fov_w / 2.0)
        K = intrinsics_matrix(fx, fy, torch.full_like(fx, width / 2.0), torch.full_like(fy, height / 2.0))
        return Cameras.from_c2w(make_w2c(R, t), K, height, width)

    def to_da3_pose_encoding(self) -> Tensor:
        """(N, 9) DA3 encoding; the principal point is dropped (DA3 assumes the image centre)."""
        c2w = self.c2w
        q = quat_wxyz_to_xyzw(rotmat_to_quat(c2w[:, :3, :3]))
        fov_h = 2.0 * torch.atan((self.height / 2.0) / self.fy)
        fov_w = 2.0 * torch.atan((self.width / 2.0) / self.fx)
        return torch.cat([c2w[:, :3, 3], q, fov_h[:, None], fov_w[:, None]], dim=-1)
