"""Small pure geometry functions shared by every stage.

Conventions (used everywhere in VoxelTTO):

* Cameras are OpenCV: x right, y down, z forward. Extrinsics are world-to-camera 4x4,
  ``x_cam = R @ x_world + t``.
* Quaternions are **(w, x, y, z)**, scalar first, Hamilton convention, and are normalised on use.
  DA3 and SciPy use (x, y, z, w); convert with :func:`quat_xyzw_to_wxyz` / :func:`quat_wxyz_to_xyzw`
  at the edges only.
* Angles are radians unless a name ends in ``_deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "Sim3",
    "check_finite",
    "check_shape",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "quat_multiply",
    "normalize_quat",
    "rotation_angle",
    "rotation_angle_deg",
    "affine_inverse",
    "make_w2c",
    "umeyama",
    "umeyama_ransac",
    "backproject_depth",
    "normalize_to_first_camera",
    "camera_centers",
]


# --------------------------------------------------------------------------------------------
# input validation: clear errors at the edges
# --------------------------------------------------------------------------------------------
def check_shape(name: str, x: Tensor, *shape: int | None) -> None:
    """Raise ``ValueError`` unless ``x`` has the trailing dims ``shape`` (None = any size)."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() < len(shape) or any(
        s is not None and x.shape[x.dim() - len(shape) + i] != s for i, s in enumerate(shape)
    ):
        want = "(..., " + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def check_finite(name: str, x: Tensor) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or inf."""
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} contains {bad} non-finite value(s) (NaN or inf)")


# --------------------------------------------------------------------------------------------
# quaternions (w, x, y, z)
# --------------------------------------------------------------------------------------------
def quat_wxyz_to_xyzw(q: Tensor) -> Tensor:
    """(w, x, y, z) -> (x, y, z, w)."""
    return torch.cat([q[..., 1:], q[..., :1]], dim=-1)


def quat_xyzw_to_wxyz(q: Tensor) -> Tensor:
    """(x, y, z, w) -> (w, x, y, z)."""
    return torch.cat([q[..., 3:], q[..., :3]], dim=-1)


def normalize_quat(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Unit quaternion; a zero quaternion becomes the identity instead of NaN (safe in hot paths)."""
    n = q.norm(dim=-1, keepdim=True)
    ident = torch.zeros_like(q)
    ident[..., 0] = 1.0
    return torch.where(n > eps, q / n.clamp_min(eps), ident)


def quat_to_rotmat(q: Tensor, *, validate: bool = True, eps: float = 1e-8) -> Tensor:
    """Rotation matrix of a (w, x, y, z) quaternion, normalised first.

    q: (..., 4) -> (..., 3, 3). With ``validate`` a near-zero quaternion raises ``ValueError``
    (degenerate input from a user); hot paths pass ``validate=False`` and get the identity there.
    """
    check_shape("quaternion", q, 4)
    if validate:
        check_finite("quaternion", q)
        if bool((q.norm(dim=-1) < eps).any()):
            raise ValueError("degenerate quaternion: norm is (near) zero, cannot define a rotation")
    w, x, y, z = normalize_quat(q).unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )  # fmt: skip
    return r.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: Tensor) -> Tensor:
    """(w, x, y, z) unit quaternion with w >= 0 of a rotation matrix (..., 3, 3) -> (..., 4).

    Picks, per matrix, the best-conditioned of the four candidate formulas (Shepperd), so it is
    accurate for every rotation including 180 degree turns.
    """
    check_shape("rotation matrix", R, 3, 3)
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4 * [w^2, x^2, y^2, z^2]
    q_abs = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    ).clamp_min(0.0)
    q_abs = torch.sqrt(q_abs)
    r21, r12 = m[..., 2, 1], m[..., 1, 2]
    r02, r20 = m[..., 0, 2], m[..., 2, 0]
    r10, r01 = m[..., 1, 0], m[..., 0, 1]
    # each row: candidate quaternion times 4 * (its largest component)
    cands = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, r21 - r12, r02 - r20, r10 - r01], dim=-1),
            torch.stack([r21 - r12, q_abs[..., 1] ** 2, r10 + r01, r02 + r20], dim=-1),
            torch.stack([r02 - r20, r10 + r01, q_abs[..., 2] ** 2, r21 + r12], dim=-1),
            torch.stack([r10 - r01, r20 + r02, r21 + r12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )
    denom = 2.0 * q_abs.clamp_min(0.1)[..., None]
    cands = cands / denom
    best = q_abs.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b of (w, x, y, z) quaternions (rotation b first, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def rotation_angle(R1: Tensor, R2: Tensor | None = None) -> Tensor:
    """Geodesic angle (radians) of R1^T R2 (or of R1 alone). (..., 3, 3) -> (...).

    Uses the quaternion of the relative rotation, ``2 atan2(|v|, |w|)``, which stays accurate near
    0 and 180 degrees where ``arccos((tr - 1) / 2)`` loses half its digits.
    """
    rel = R1 if R2 is None else R1.transpose(-1, -2) @ R2
    q = rotmat_to_quat(rel)
    return 2.0 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0].abs())


def rotation_angle_deg(R1: Tensor, R2: Tensor | None = None) -> Tensor:
    """:func:`rotation_angle` in degrees."""
    return torch.rad2deg(rotation_angle(R1, R2))


# --------------------------------------------------------------------------------------------
# rigid transforms
# --------------------------------------------------------------------------------------------
def affine_inverse(T: Tensor) -> Tensor:
    """Inverse of rigid 4x4 (or 3x4) transforms [R | t] -> [R^T | -R^T t], as (..., 4, 4)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros(T.shape[:-2] + (4, 4), dtype=T.dtype, device=T.device)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def make_w2c(R: Tensor, t: Tensor) -> Tensor:
    """4x4 from rotation (..., 3, 3) and translation (..., 3)."""
    out = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def camera_centers(w2c: Tensor) -> Tensor:
    """World-space camera centres -R^T t of world-to-camera (..., 4, 4) -> (..., 3)."""
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3:]
    return (-R.transpose(-1, -2) @ t)[..., 0]


@dataclass(frozen=True)
class Sim3:
    """Similarity acting on world points: ``x' = s R x + t``.

    s: () float; R: (3, 3); t: (3,).
    """

    s: Tensor
    R: Tensor
    t: Tensor

    @staticmethod
    def identity(dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Sim3:
        return Sim3(
            torch.ones((), dtype=dtype, device=device),
            torch.eye(3, dtype=dtype, device=device),
            torch.zeros(3, dtype=dtype, device=device),
        )

    def to(self, *args, **kwargs) -> Sim3:
        """The same transform with its tensors moved / cast (``Tensor.to``'s arguments)."""
        return Sim3(self.s.to(*args, **kwargs), self.R.to(*args, **kwargs), self.t.to(*args, **kwargs))

    def apply_points(self, x: Tensor) -> Tensor:
        """x: (..., 3) -> (..., 3)."""
        return self.s * (x @ self.R.transpose(-1, -2)) + self.t

    def apply_w2c(self, w2c: Tensor) -> Tensor:
        """World-to-camera matrices for the transformed world so projections are unchanged.

        Camera-space coordinates (and so depth) get multiplied by ``s``; intrinsics stay.
        w2c: (..., 4, 4) -> (..., 4, 4).
        """
        Rc = w2c[..., :3, :3]
        tc = w2c[..., :3, 3]
        R_new = Rc @ self.R.transpose(-1, -2)
        t_new = self.s * tc - (R_new @ self.t[..., None])[..., 0]
        return make_w2c(R_new, t_new)

    def inverse(self) -> Sim3:
        Rt = self.R.transpose(-1, -2)
        return Sim3(1.0 / self.s, Rt, -(Rt @ self.t) / self.s)

    def compose(self, other: Sim3) -> Sim3:
        """self after other: x -> self(other(x))."""
        return Sim3(self.s * other.s, self.R @ other.R, self.s * (self.R @ other.t) + self.t)

    def matrix(self) -> Tensor:
        """4x4 homogeneous matrix [sR | t]."""
        return make_w2c(self.s * self.R, self.t)


# --------------------------------------------------------------------------------------------
# alignment
# --------------------------------------------------------------------------------------------
def umeyama(src: Tensor, dst: Tensor, *, with_scale: bool = True, weights: Tensor | None = None) -> Sim3:
    """Least-squares similarity (Umeyama 1991) with ``dst ~= s R src + t``.

    src, dst: (N, 3); weights: optional (N,) non-negative. Computed in float64.
    ``with_scale=False`` gives the SE(3) fit (s = 1).
    """
    check_shape("src", src, None, 3)
    check_shape("dst", dst, None, 3)
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must match, got {tuple(src.shape)} and {tuple(dst.shape)}")
    if src.shape[0] < 3:
        raise ValueError(f"Umeyama alignment needs at least 3 points, got {src.shape[0]}")
    check_finite("src", src)
    check_finite("dst", dst)
    dtype = src.dtype
    x = src.double()
    y = dst.double()
    w = torch.ones(x.shape[0], dtype=torch.float64, device=x.device) if weights is None else weights.double()
    if bool((w < 0).any()) or float(w.sum()) <= 0:
        raise ValueError("Umeyama weights must be non-negative with a positive sum")
    w = w / w.sum()
    mx = (w[:, None] * x).sum(0)
    my = (w[:, None] * y).sum(0)
    xc = x - mx
    yc = y - my
    cov = (w[:, None, None] * yc[:, :, None] * xc[:, None, :]).sum(0)
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.ones(3, dtype=torch.float64, device=x.device)
    if torch.det(U) * torch.det(Vh) < 0:
        d[2] = -1.0
    R = U @ torch.diag(d) @ Vh
    var_x = (w * (xc * xc).sum(-1)).sum()
    if with_scale:
        if var_x <= 1e-300:
            raise ValueError("Umeyama alignment: source points are all identical (zero variance)")
        s = (S * d).sum() / var_x
    else:
        s = torch.ones((), dtype=torch.float64, device=x.device)
    t = my - s * (R @ mx)
    return Sim3(s.to(dtype), R.to(dtype), t.to(dtype))


def umeyama_ransac(
    src: Tensor,
    dst: Tensor,
    *,
    with_scale: bool = True,
    iterations: int = 10,
    threshold: float | None = None,
    generator: torch.Generator | None = None,
) -> Sim3:
    """Umeyama inside RANSAC, as DA3 aligns camera centres for 10+ views.

    Each iteration fits a random subset of ceil(N/2) points; inliers are the points whose residual
    is below ``threshold`` (default: the median nearest-neighbour distance of ``dst``); the best
    inlier set is refit. Deterministic for a given ``generator``.
    """
    n = src.shape[0]
    if n < 6:
        return umeyama(src, dst, with_scale=with_scale)
    if threshold is None:
        d = torch.cdist(dst.double(), dst.double())
        d.fill_diagonal_(float("inf"))
        threshold = float(d.min(dim=1).values.median())
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    k = math.ceil(n / 2)
    best_inliers = None
    best_count = -1
    for _ in range(iterations):
        idx = torch.randperm(n, generator=gen)[:k].to(src.device)
        try:
            sim = umeyama(src[idx], dst[idx], with_scale=with_scale)
        except ValueError:
            continue
        res = (sim.apply_points(src.double().to(sim.R.dtype)) - dst).norm(dim=-1)
        inl = res <= threshold
        if int(inl.sum()) > best_count:
            best_count, best_inliers = int(inl.sum()), inl
    if best_inliers is None or best_count < 3:
        return umeyama(src, dst, with_scale=with_scale)
    return umeyama(src[best_inliers], dst[best_inliers], with_scale=with_scale)


# --------------------------------------------------------------------------------------------
# depth and camera sets
# --------------------------------------------------------------------------------------------
def backproject_depth(depth: Tensor, K: Tensor, w2c: Tensor, *, kind: str = "z") -> Tensor:
    """World points of every pixel centre.

    depth: (N, H, W) camera z (``kind="z"``) or distance along the unit ray (``kind="ray"``);
    K: (N, 3, 3) pixel intrinsics; w2c: (N, 4, 4). Returns (N, H, W, 3).
    Pixel (x, y) has its centre at (x + 0.5, y + 0.5).
    """
    check_shape("depth", depth, None, None)
    n, h, w = depth.shape[-3:]
    dtype, dev = depth.dtype, depth.device
    ys = torch.arange(h, dtype=dtype, device=dev) + 0.5
    xs = torch.arange(w, dtype=dtype, device=dev) + 0.5
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    pix = torch.stack([gx, gy, torch.ones_like(gx)], dim=-1)  # (H, W, 3)
    Kinv = torch.linalg.inv(K.to(dtype))
    dirs = torch.einsum("nij,hwj->nhwi", Kinv, pix)  # z = 1
    if kind == "ray":
        dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    elif kind != "z":
        raise ValueError(f"kind must be 'z' or 'ray', got {kind!r}")
    pts_cam = dirs * depth[..., None]
    c2w = affine_inverse(w2c.to(dtype))
    return torch.einsum("nij,nhwj->nhwi", c2w[:, :3, :3], pts_cam) + c2w[:, None, None, :3, 3]


def normalize_to_first_camera(w2c: Tensor, *, eps: float = 1e-8) -> tuple[Tensor, Sim3]:
    """Express a camera set in the first camera's frame and rescale to unit mean centre distance.

    This is the TTO convention: the first camera becomes the identity and translations are
    divided by the mean norm of the camera centres (over all views, the first counts as 0).
    When all centres coincide the scale is left at 1.

    w2c: (M, 4, 4). Returns the normalised (M, 4, 4) and the :class:`Sim3` mapping the original
    world to the normalised one (``sim.inverse()`` undoes it).
    """
    check_shape("extrinsics", w2c, None, 4, 4)
    first = w2c[0]
    to_first = Sim3(torch.ones((), dtype=w2c.dtype, device=w2c.device), first[:3, :3], first[:3, 3])
    w2c_first = to_first.apply_w2c(w2c)
    mean_dist = camera_centers(w2c_first).norm(dim=-1).mean()
    s = torch.where(mean_dist > eps, 1.0 / mean_dist.clamp_min(eps), torch.ones_like(mean_dist))
    scale = Sim3(s, torch.eye(3, dtype=w2c.dtype, device=w2c.device), torch.zeros(3, dtype=w2c.dtype,
                                                                                  device=w2c.device))
    sim = scale.compose(to_first)
    return sim.apply_w2c(w2c), sim
