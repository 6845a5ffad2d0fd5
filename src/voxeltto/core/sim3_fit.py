"""The robust, confidence-weighted Sim(3) fit (chaining the windows of a long sequence):
:func:`robust_sim3` with its settings in one :class:`RobustSim3Options`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from .geometry import Sim3, check_finite, check_shape, umeyama, umeyama_ransac

__all__ = ["ROBUST_LOSSES", "RobustSim3Fit", "RobustSim3Options", "robust_sim3", "weighted_median"]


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


@dataclass(frozen=True)
class RobustSim3Options:
    """The settings of :func:`robust_sim3` (its docstring has the method)."""

    loss: str = "geman_mcclure"
    """The robust loss after the warm-up: one of :data:`ROBUST_LOSSES`."""
    warmup: int = 5
    """Huber iterations first (convex: they move a least-squares start into the true fit's basin)."""
    init: str = "umeyama"
    """The start: ``umeyama`` (confidence-weighted) or ``ransac`` (:func:`umeyama_ransac`)."""
    init_sim: Sim3 | None = None
    """A given start, instead of ``init``."""
    loss_scale: float | None = None
    """The loss's k (None: the 95 %-efficiency constant of the loss)."""
    max_iter: int = 100
    tol: float = 1e-10
    """Stop when the fitted dst points move less than this x the scene scale."""
    inlier_sigmas: float = 3.0
    """Inliers (statistics only): residual <= this x sigma."""
    min_sigma: float = 1e-9
    """Floor of the robust scale, x the scene scale."""
    with_scale: bool = True
    """False: a rigid fit (s = 1)."""
    collinear_tol: float = 1e-10
    """src / dst whose second covariance axis is below this x the first are refused as collinear."""

    def validate(self) -> RobustSim3Options:
        if self.loss not in ROBUST_LOSSES:
            raise ValueError(f"unknown robust loss {self.loss!r}; choose one of {ROBUST_LOSSES}")
        if self.init not in ("umeyama", "ransac"):
            raise ValueError(f"init must be 'umeyama' or 'ransac', got {self.init!r}")
        return self


def robust_sim3(src: Tensor, dst: Tensor, conf: Tensor | None = None,
                options: RobustSim3Options | None = None, **overrides) -> RobustSim3Fit:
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
    opt = dataclasses.replace(options or RobustSim3Options(), **overrides).validate()
    x, y, c = _checked(src, dst, conf)
    active = c > 0
    if int(active.sum()) < 3:
        raise ValueError(
            f"robust Sim(3) fit needs at least 3 points with positive confidence, got {int(active.sum())}"
        )
    _check_spread("src", x[active], c[active], opt.collinear_tol)
    _check_spread("dst", y[active], c[active], opt.collinear_tol)
    scene = _rms_spread(y, c)  # tolerances only; includes outliers (an upper bound)
    sigma_floor = max(opt.min_sigma, 8.0 * torch.finfo(src.dtype).eps) * scene
    k_loss = {name: (opt.loss_scale if (opt.loss_scale is not None and name == opt.loss) else _LOSS_C[name])
              for name in ROBUST_LOSSES}

    def scale_of(r: Tensor) -> float:
        return max(float(weighted_median(r[active], c[active])) / _CHI3_MEDIAN, sigma_floor)

    sim, r, it, converged = _irls(x, y, c, active, _start(x, y, c, active, opt), opt, k_loss, scale_of, scene)
    sigma = scale_of(r)
    rho = _irls_weights(r / (k_loss[opt.loss] * sigma), opt.loss)
    thr = opt.inlier_sigmas * sigma
    inl = active & (r <= thr)
    dtype = src.dtype
    return RobustSim3Fit(
        sim=Sim3(sim.s.to(dtype), sim.R.to(dtype), sim.t.to(dtype)),
        weights=(c * rho).to(dtype),
        robust_weights=rho.to(dtype),
        residuals=r.to(dtype),
        sigma=sigma,
        median_residual=float(weighted_median(r[active], c[active])),
        inlier_rms=float(r[inl].pow(2).mean().sqrt()) if bool(inl.any()) else float("nan"),
        inlier_fraction=float(inl.sum()) / float(active.sum()),
        inlier_threshold=thr,
        scene_scale=_rms_spread(y, c * rho),
        iterations=it,
        converged=converged,
    )


def _checked(src: Tensor, dst: Tensor, conf: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """(src, dst, conf) in float64 after the shape, finiteness and sign checks."""
    check_shape("src", src, None, 3)
    check_shape("dst", dst, None, 3)
    if src.dim() != 2 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    check_finite("src", src)
    check_finite("dst", dst)
    n = src.shape[0]
    x, y = src.double(), dst.double()
    if conf is None:
        return x, y, torch.ones(n, dtype=torch.float64, device=x.device)
    if conf.shape != (n,):
        raise ValueError(f"conf must have shape ({n},), got {tuple(conf.shape)}")
    check_finite("conf", conf)
    c = conf.double()
    if bool((c < 0).any()):
        raise ValueError("conf must be non-negative")
    return x, y, c


def _start(x: Tensor, y: Tensor, c: Tensor, active: Tensor, opt: RobustSim3Options) -> Sim3:
    if opt.init_sim is not None:
        return Sim3(*(torch.as_tensor(v, dtype=torch.float64, device=x.device)
                      for v in (opt.init_sim.s, opt.init_sim.R, opt.init_sim.t)))
    if opt.init == "ransac":
        return umeyama_ransac(x[active], y[active], with_scale=opt.with_scale)
    return umeyama(x, y, with_scale=opt.with_scale, weights=c)


def _irls(x: Tensor, y: Tensor, c: Tensor, active: Tensor, sim: Sim3, opt: RobustSim3Options,
          k_loss: dict[str, float], scale_of, scene: float) -> tuple[Sim3, Tensor, int, bool]:
    """The IRLS iterations from ``sim``: (fit, residuals, iterations, converged)."""
    def residuals(sm: Sim3) -> Tensor:
        return (sm.apply_points(x) - y).norm(dim=-1)

    it = 0
    r = residuals(sim)
    for it in range(1, opt.max_iter + 1):  # noqa: B007
        name = "huber" if it <= opt.warmup else opt.loss
        w = c * _irls_weights(r / (k_loss[name] * scale_of(r)), name)
        if int((w > 0).sum()) < 3:  # tukey rejected nearly everything: keep the last estimate
            break
        new = umeyama(x, y, with_scale=opt.with_scale, weights=w)
        move = float((new.apply_points(x) - sim.apply_points(x)).norm(dim=-1)[active].max())
        sim = new
        r = residuals(sim)
        if it > opt.warmup and move <= opt.tol * scene:
            return sim, r, it, True
    return sim, r, it, False
