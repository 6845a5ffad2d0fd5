"""Densification and pruning: 3D Gaussian Splatting's adaptive density control.

The rule (Kerbl et al. 2023, Sec. 5.2; gsplat's ``DefaultStrategy`` without opacity resets):

* every step each Gaussian in the view's frustum adds the norm of its screen-space mean gradient
  ``|dL/du|`` (NDC units: pixels times W/2 and H/2) to a running sum and 1 to its count;
* every ``densify_every`` steps from ``densify_start`` to ``densify_stop_frac * steps``, the
  Gaussians whose mean gradient ``sum / count`` is at least ``grad_threshold`` grow: those whose
  largest scale is at most ``dense_frac * extent`` are **cloned** (a copy in place), the others are
  **split** into two whose means are drawn from the Gaussian and whose scales are divided by 1.6;
  then every Gaussian below ``prune_opacity`` is **pruned**, and the sums restart;
* Adam's moments follow their rows: kept rows keep them, new rows start at zero (as 3DGS).

Why not gsplat's ``strategy`` module itself: it reads the gradient of ``info["means2d"]``, the
projected means that gsplat's rasterizer returns as a tensor of the graph. The project's renderers
take world means and project inside their kernels (compiled CPU, Triton, reference alike), so no
such tensor exists. The same quantity is recovered from the world-space gradient: at fixed camera
depth z, moving the mean by dx along the camera's x axis moves its pixel by fx dx / z, so

    dL/du = (z / fx) dL/dx_cam,     dL/dv = (z / fy) dL/dy_cam

(exact for the mean's own term; the projected covariance's dependence on x, a term of relative
size x / z in the Jacobian, is left out, as it is of 3DGS's 2D gradient by construction).
gsplat also has no CPU path, and this project's runs are CPU first.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from voxeltto.core import Cameras
from voxeltto.core.geometry import normalize_quat, quat_to_rotmat

__all__ = ["DensityStats", "densify_and_prune", "screen_grad_norm"]


def screen_grad_norm(means: Tensor, grad: Tensor, camera: Cameras, near: float = 0.01) -> tuple[Tensor,
                                                                                                Tensor]:
    """(|dL/du| in NDC units, in-frustum mask) per Gaussian of one view (module doc); means and
    grad (N, 3) in world units, camera a single view."""
    w2c, K = camera.w2c[0].to(means), camera.K[0].to(means)
    R, t = w2c[:3, :3], w2c[:3, 3]
    xc = means @ R.T + t
    gc = grad @ R.T  # the gradient is a covector; R orthonormal: the same rotation
    z = xc[:, 2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    zs = z.clamp_min(near)
    u = fx * xc[:, 0] / zs + cx
    v = fy * xc[:, 1] / zs + cy
    W, H = camera.width, camera.height
    inside = (z > near) & (u > -0.15 * W) & (u < 1.15 * W) & (v > -0.15 * H) & (v < 1.15 * H)
    gu = gc[:, 0] * zs / fx * (W / 2)
    gv = gc[:, 1] * zs / fy * (H / 2)
    return torch.sqrt(gu * gu + gv * gv), inside


@dataclass
class DensityStats:
    """Running sums of the screen-space gradient norms and the counts of views that saw each row."""

    grad_sum: Tensor
    count: Tensor

    @staticmethod
    def zeros(n: int) -> DensityStats:
        return DensityStats(torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64))

    def add(self, norm: Tensor, seen: Tensor) -> None:
        self.grad_sum += torch.where(seen, norm.double(), 0.0)
        self.count += seen.double()

    def mean(self) -> Tensor:
        return self.grad_sum / self.count.clamp_min(1)


def _edit_rows(adam, index: Tensor, n_new: int) -> None:
    """Adam's per-parameter state to the rows ``index`` of the old tensors, then ``n_new`` rows of zeros."""
    for st in adam.state:
        for key in ("m", "v"):
            if key in st:
                old = st[key][index]
                st[key] = torch.cat([old, old.new_zeros((n_new, *old.shape[1:]))]).contiguous()


@torch.no_grad()
def densify_and_prune(params: dict[str, Tensor], optimizers: dict, stats: DensityStats, *, extent: float,
                      grad_threshold: float, dense_frac: float, prune_opacity: float, max_gaussians: int,
                      generator: torch.Generator, grow: bool = True,
                      carry: dict[str, Tensor] | None = None) -> dict[str, int]:
    """One density-control step on ``params`` (replaced in place in the dict, new leaf tensors) and
    the matching rows of ``optimizers`` ({group: Adam over [params[group]]}); returns the counts
    {"cloned", "split", "pruned", "gaussians"}. ``grow=False`` prunes only. ``carry``: per-row
    tensors that are not optimised (the 3D filter's variances), replaced in the dict the same way
    (a child takes its parent's row)."""
    n = params["means"].shape[0]
    mean_grad = stats.mean()
    big = params["log_scales"].exp().amax(dim=1) > dense_frac * extent
    opacity = torch.sigmoid(params["logit_opacities"].detach())
    finite = torch.stack([torch.isfinite(p.detach().reshape(n, -1)).all(1) for p in params.values()]).all(0)
    alive = (opacity >= prune_opacity) & finite
    # children inherit their parent's opacity: 3DGS grows, then prunes all rows, so a transparent
    # Gaussian is removed, never grown
    want = (mean_grad >= grad_threshold) & torch.isfinite(mean_grad) & alive if grow else \
        torch.zeros(n, dtype=torch.bool)
    room = max(0, max_gaussians - n)
    clone = want & ~big
    split = want & big
    # beyond the budget: the largest gradients first (a split adds one row net, a clone one)
    if int(clone.sum() + split.sum()) > room:
        order = torch.argsort(torch.where(want, mean_grad, -1.0), descending=True)
        keep = torch.zeros(n, dtype=torch.bool)
        keep[order[:room]] = True
        clone &= keep
        split &= keep
    ci = torch.nonzero(clone).flatten()
    si = torch.nonzero(split).flatten()
    new: dict[str, list[Tensor]] = {k: [] for k in params}
    for k, p in params.items():
        new[k].append(p.detach()[ci])
    if len(si):
        # two children per split parent, drawn from the parent: mean + R diag(s) eps
        s = params["log_scales"].detach()[si].exp()
        R = quat_to_rotmat(normalize_quat(params["quats"].detach()[si]), validate=False)
        for _ in range(2):
            eps = torch.randn(len(si), 3, generator=generator, dtype=s.dtype)
            new["means"].append(params["means"].detach()[si] + (R @ (s * eps)[..., None])[..., 0])
            new["log_scales"].append(params["log_scales"].detach()[si] - torch.log(torch.tensor(1.6)))
            for k in ("quats", "logit_opacities", "sh0", "shN"):
                new[k].append(params[k].detach()[si])
    ki = torch.nonzero(~split & alive).flatten()
    n_grown = len(ci) + 2 * len(si)
    for k in list(params):
        rows = torch.cat([params[k].detach()[ki], *new[k]]).contiguous().requires_grad_(True)
        params[k] = rows
        opt = optimizers[k]
        opt.params[0] = rows
        _edit_rows(opt, ki, n_grown)
    for k, t in (carry or {}).items():
        carry[k] = torch.cat([t[ki], t[ci], t[si], t[si]]).contiguous()
    pruned = int(n - len(si) - len(ki))
    return {"cloned": int(len(ci)), "split": int(len(si)), "pruned": pruned,
            "gaussians": int(len(ki) + n_grown)}
