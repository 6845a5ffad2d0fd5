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
    "RobustSim3Fit",
    "robust_sim3",
    "weighted_median",
    "ROBUST_LOSSES",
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
# robust, confidence-weighted Sim(3) (chaining windows of a long sequence)
# --------------------------------------------------------------------------------------------
ROBUST_LOSSES = ("huber", "cauchy", "geman_mcclure", "tukey")
# tuning constants c (in units of the residual scale sigma) with 95 % efficiency for Gaussian noise
_LOSS_C = {"huber": 1.345, "cauchy": 2.3849, "geman_mcclure": 2.9846, "tukey": 4.6851}
_CHI3_MEDIAN = 1.5382  # median of |n| for n ~ N(0, I_3): sigma = median(r) / 1.5382


def weighted_median(x: Tensor, w: Tensor) -> Tensor:
    """Lower weighted median of x (N,) with weights w (N,) >= 0, sum > 0: the smallest x_i whose
    cumulative weight (x sorted ascending) reaches half the total. Equals ``x.median()`` for equal
    weights (torch's median is the lower one for even N too)."""
    xs, order = torch.sort(x)
    cw = torch.cumsum(w[order], 0)
    i = int(torch.searchsorted(cw, 0.5 * cw[-1]).clamp_max(len(x) - 1))
    return xs[i]


def _irls_weights(u: Tensor, loss: str) -> Tensor:
    """IRLS weight psi(u) / u of the standardised residual u = r / (c sigma) >= 0."""
    if loss == "huber":
        return torch.where(u <= 1.0, torch.ones_like(u), 1.0 / u.clamp_min(1.0))
    if loss == "cauchy":
        return 1.0 / (1.0 + u * u)
    if loss == "geman_mcclure":
        return 1.0 / (1.0 + u * u) ** 2
    if loss == "tukey":
        return torch.where(u < 1.0, (1.0 - u * u) ** 2, torch.zeros_like(u))
    raise ValueError(f"unknown robust loss {loss!r}; choose one of {ROBUST_LOSSES}")


@dataclass(frozen=True)
class RobustSim3Fit:
    """Result of :func:`robust_sim3` (tensors in the input dtype, floats in dst units).

    sim: the fitted ``dst ~= s R src + t``; weights: (N,) final IRLS weights c_i rho_i (the given
    confidence times the robust weight in [0, 1]; 0 for rejected points); robust_weights: (N,)
    rho_i alone; residuals: (N,) ``|s R src_i + t - dst_i|``; sigma: the final robust residual
    scale; median_residual: confidence-weighted median of the residuals; inlier_rms: RMS residual
    of the inliers (residual <= ``inlier_threshold``); inlier_fraction: the inliers' share of the
    points with positive confidence; inlier_threshold: the threshold used; scene_scale: the
    RMS distance of dst from its centroid under the final weights (so outliers do not inflate
    it; divide residuals by it for unit-free numbers); iterations: IRLS iterations run;
    converged: whether the update fell below ``tol`` before ``max_iter``.
    """

    sim: Sim3
    weights: Tensor
    robust_weights: Tensor
    residuals: Tensor
    sigma: float
    median_residual: float
    inlier_rms: float
    inlier_fraction: float
    inlier_threshold: float
    scene_scale: float
    iterations: int
    converged: bool

    def summary(self) -> dict:
        """The residual statistics as plain floats (for summary.json)."""
        return {
            "scale": float(self.sim.s),
            "median_residual": self.median_residual,
            "inlier_rms": self.inlier_rms,
            "inlier_fraction": self.inlier_fraction,
            "inlier_threshold": self.inlier_threshold,
            "sigma": self.sigma,
            "scene_scale": self.scene_scale,
            "iterations": self.iterations,
            "converged": self.converged,
        }


def _rms_spread(y: Tensor, w: Tensor) -> float:
    """sqrt(sum_i w_i |y_i - mean_w y|^2 / sum_i w_i) of (N, 3) points, weights (N,) >= 0."""
    wn = w / w.sum().clamp_min(1e-300)
    return float(((wn * ((y - (wn[:, None] * y).sum(0)) ** 2).sum(-1)).sum()).sqrt())


def _check_spread(name: str, x: Tensor, w: Tensor, rel: float) -> None:
    """Raise unless the w-weighted points x (N, 3) span a plane (two non-negligible axes)."""
    wn = w / w.sum()
    xc = x - (wn[:, None] * x).sum(0)
    cov = (wn[:, None, None] * xc[:, :, None] * xc[:, None, :]).sum(0)
    ev = torch.linalg.eigvalsh(cov)  # ascending
    if float(ev[2]) <= 0.0 or float(ev[1]) <= rel * float(ev[2]):
        raise ValueError(
            f"robust Sim(3) fit: the {name} points with positive confidence are (nearly) "
            f"{'identical' if float(ev[2]) <= 0.0 else 'collinear'}, so the rotation about their "
            "line is undetermined; give at least 3 non-collinear correspondences"
        )


def robust_sim3(
    src: Tensor,
    dst: Tensor,
    conf: Tensor | None = None,
    *,
    loss: str = "geman_mcclure",
    warmup: int = 5,
    init: str = "umeyama",
    init_sim: Sim3 | None = None,
    loss_scale: float | None = None,
    max_iter: int = 100,
    tol: float = 1e-10,
    inlier_sigmas: float = 3.0,
    min_sigma: float = 1e-9,
    with_scale: bool = True,
    collinear_tol: float = 1e-10,
) -> RobustSim3Fit:
    """Confidence-weighted Sim(3) by iteratively reweighted least squares: ``dst ~= s R src + t``.

    src, dst: (N, 3) corresponding points (e.g. the overlap views' pixels as predicted by two
    windows, world frames of window k and of the chain); conf: optional (N,) >= 0 confidence
    (default 1); a point with conf 0 never takes part. float32 or float64; the maths runs in
    float64 and the Sim3 comes back in the input dtype.

    Each iteration, with r_i = |s R src_i + t - dst_i| for the current estimate:

    * robust scale sigma = weighted_median_i(r_i; c_i) / 1.5382 (a MAD-type estimate: the median
      of a 3-D Gaussian residual's norm is 1.5382 sigma), floored at max(``min_sigma``, 8 eps of
      the input dtype) x the scene scale, so that an exact fit does not divide by zero and float32
      rounding is not mistaken for signal;
    * weights w_i = c_i rho(r_i / (k sigma)) with rho(u) = psi(u) / u of the loss: Huber
      (1 or 1/u; k = 1.345), Cauchy (1/(1+u^2); 2.3849), Geman-McClure (1/(1+u^2)^2; 2.9846) or
      Tukey ((1-u^2)^2 for u < 1, else 0; 4.6851), k giving 95 % Gaussian efficiency;
    * the weighted Umeyama fit (:func:`umeyama`) with w_i, i.e. argmin sum_i w_i |s R x_i + t - y_i|^2.

    The start is the confidence-weighted Umeyama fit (``init="umeyama"``), the RANSAC fit
    (``"ransac"``: :func:`umeyama_ransac`, unweighted) or ``init_sim``. The first ``warmup``
    iterations use Huber (convex: it moves a least-squares start, biased by outliers, into the
    basin of the true fit), the rest ``loss``; a redescending loss (Geman-McClure, Cauchy,
    Tukey) then gives gross outliers (near-)zero weight, so they stop biasing the fit at all.
    Stops when the largest change of the fitted dst points is below ``tol`` x scene scale.
    Inliers (for the statistics only) are the points with r_i <= ``inlier_sigmas`` x sigma.

    Robust to: gross outliers among the correspondences (wrong depths, sky, moving objects,
    mismatched pixels) and to noise of varying size (down-weighted by conf). Not robust to a wrong
    correspondence of the whole set (e.g. two windows' overlap views swapped or a mirrored scene):
    the fit then is a confident wrong answer; check ``inlier_fraction``/``median_residual``.
    Breakdown: the median scale breaks down when outliers hold 50 % of the confidence mass, and
    an IRLS converges to the nearest minimum of its start. Measured (400 points, noise 1e-4 of the
    scene, Geman-McClure): scattered gross outliers are rejected up to 50 %; outliers displaced
    coherently (a second, shifted copy of part of the scene) up to 45 % (tested: 30 %); at 50 %
    such a copy is as good a fit as the truth (Cauchy and Huber then land between the two). Huber
    alone keeps a bias of a few 1e-4 of the scene at 30-45 %. For harder cases start from
    ``init="ransac"`` or an ``init_sim`` (e.g. the previous window's chained pose).

    Raises ``ValueError`` for mismatched shapes, non-finite input, negative confidence, fewer than
    3 points with positive confidence, or (nearly) collinear src/dst among them.
    """
    check_shape("src", src, None, 3)
    check_shape("dst", dst, None, 3)
    if src.dim() != 2 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    if loss not in ROBUST_LOSSES:
        raise ValueError(f"unknown robust loss {loss!r}; choose one of {ROBUST_LOSSES}")
    if init not in ("umeyama", "ransac"):
        raise ValueError(f"init must be 'umeyama' or 'ransac', got {init!r}")
    check_finite("src", src)
    check_finite("dst", dst)
    n = src.shape[0]
    dtype = src.dtype
    x, y = src.double(), dst.double()
    if conf is None:
        c = torch.ones(n, dtype=torch.float64, device=x.device)
    else:
        if conf.shape != (n,):
            raise ValueError(f"conf must have shape ({n},), got {tuple(conf.shape)}")
        check_finite("conf", conf)
        c = conf.double()
        if bool((c < 0).any()):
            raise ValueError("conf must be non-negative")
    active = c > 0
    if int(active.sum()) < 3:
        raise ValueError(
            f"robust Sim(3) fit needs at least 3 points with positive confidence, got {int(active.sum())}"
        )
    _check_spread("src", x[active], c[active], collinear_tol)
    _check_spread("dst", y[active], c[active], collinear_tol)
    scene = _rms_spread(y, c)  # tolerances only; includes outliers (an upper bound)
    sigma_floor = max(min_sigma, 8.0 * torch.finfo(dtype).eps) * scene
    k_loss = {name: (loss_scale if (loss_scale is not None and name == loss) else _LOSS_C[name])
              for name in ROBUST_LOSSES}

    def fit(w: Tensor) -> Sim3:
        return umeyama(x, y, with_scale=with_scale, weights=w)

    if init_sim is not None:
        sim = Sim3(*(torch.as_tensor(v, dtype=torch.float64, device=x.device)
                     for v in (init_sim.s, init_sim.R, init_sim.t)))
    elif init == "ransac":
        sim = umeyama_ransac(x[active], y[active], with_scale=with_scale)
    else:
        sim = fit(c)

    def residuals(sm: Sim3) -> Tensor:
        return (sm.apply_points(x) - y).norm(dim=-1)

    def scale_of(r: Tensor) -> float:
        return max(float(weighted_median(r[active], c[active])) / _CHI3_MEDIAN, sigma_floor)

    converged = False
    it = 0
    r = residuals(sim)
    for it in range(1, max_iter + 1):  # noqa: B007
        name = "huber" if it <= warmup else loss
        sigma = scale_of(r)
        rho = _irls_weights(r / (k_loss[name] * sigma), name)
        w = c * rho
        if int((w > 0).sum()) < 3:  # tukey rejected nearly everything: keep the last estimate
            break
        new = fit(w)
        move = float((new.apply_points(x) - sim.apply_points(x)).norm(dim=-1)[active].max())
        sim = new
        r = residuals(sim)
        if it > warmup and move <= tol * scene:
            converged = True
            break
    sigma = scale_of(r)
    rho = _irls_weights(r / (k_loss[loss] * sigma), loss)
    thr = inlier_sigmas * sigma
    inl = active & (r <= thr)
    med = float(weighted_median(r[active], c[active]))
    rms = float(r[inl].pow(2).mean().sqrt()) if bool(inl.any()) else float("nan")
    return RobustSim3Fit(
        sim=Sim3(sim.s.to(dtype), sim.R.to(dtype), sim.t.to(dtype)),
        weights=(c * rho).to(dtype),
        robust_weights=rho.to(dtype),
        residuals=r.to(dtype),
        sigma=sigma,
        median_residual=med,
        inlier_rms=rms,
        inlier_fraction=float(inl.sum()) / float(active.sum()),
        inlier_threshold=thr,
        scene_scale=_rms_spread(y, c * rho),
        iterations=it,
        converged=converged,
    )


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
