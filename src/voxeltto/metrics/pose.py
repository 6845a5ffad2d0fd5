"""Pose metrics: per-view rotation geodesic angle (degrees) and camera-centre error, mean and max.

Both trajectories are world-to-camera (M, 4, 4) OpenCV matrices (or :class:`Cameras`). Alignment:

* ``"first_camera"`` (the paper's, for TTO): each trajectory is put in its first camera's frame
  and scaled to unit mean camera-centre distance (:func:`core.geometry.normalize_to_first_camera`);
  the prediction is then mapped into the ground-truth world by undoing the ground truth's
  normalisation, so translation errors are in ground-truth units.
* ``"umeyama"`` (methods without TTO): the Sim(3) that best maps predicted camera centres onto the
  ground-truth ones (:func:`core.geometry.umeyama`, as evo's ``align=True, correct_scale=True``)
  is applied to the whole predicted poses, rotations included. Needs >= 3 views. Centres alone do
  not fix the rotation when they are (nearly) coplanar or collinear, as on orbits and forward
  walks: a mirror-free rotation about the plane (or line) fits them as well, so the fit's rotation
  is arbitrary there. When the ground-truth centres' singular values say so (s3 / s1 < 1e-2:
  planar; s2 / s1 < 1e-2: collinear), the fit also matches three points per camera along its own
  axes, c + sigma R^T e_k, with sigma each trajectory's own centre spread (so the offsets scale with
  the trajectory), which pins the rotation; the result says so (``align_note``). This is the
  alignment the paper names (§ Preliminaries and Challenges: "Even after Umeyama SIM(3)
  alignment").
* ``"umeyama_axes"`` (pose-aware): the same fit on the centres and the three axis points of every
  camera, always. Near-degenerate noisy trajectories (a pan with a small translation) pass the
  degeneracy test, and there the centres alone can fit a rotation that turns every camera around
  (180 degrees off); the axis points weigh each camera's orientation as much as its position.
* ``"none"``: compared as given.

Translation error = ||c_pred - c_gt|| of the aligned camera centres (ground-truth units).
"""

from __future__ import annotations

import torch
from torch import Tensor

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import (
    Sim3,
    camera_centers,
    check_finite,
    check_shape,
    normalize_to_first_camera,
    rotation_angle_deg,
    umeyama,
)

__all__ = ["ALIGNS", "align_poses", "pose_errors", "degeneracy"]

ALIGNS = ("first_camera", "umeyama", "umeyama_axes", "none")


def _as_w2c(name: str, x: Tensor | Cameras) -> Tensor:
    w2c = x.w2c if isinstance(x, Cameras) else x
    check_shape(name, w2c, None, 4, 4)
    if w2c.dim() != 3:
        raise ValueError(f"{name} must be (M, 4, 4) world-to-camera matrices, got {tuple(w2c.shape)}")
    check_finite(name, w2c)
    return w2c.double()


def align_poses(pred: Tensor | Cameras, gt: Tensor | Cameras, align: str = "umeyama") -> tuple[Tensor, Sim3]:
    """Predicted w2c (M, 4, 4) expressed in the ground-truth world, and the Sim(3) used (float64)."""
    p = _as_w2c("predicted poses", pred)
    g = _as_w2c("ground-truth poses", gt).to(p.device)
    if p.shape != g.shape:
        raise ValueError(f"predicted ({p.shape[0]}) and ground-truth ({g.shape[0]}) view counts differ")
    if p.shape[0] == 0:
        raise ValueError("pose metrics need at least one view")
    if align == "none":
        sim = Sim3.identity(torch.float64, p.device)
    elif align == "first_camera":
        _, sim_p = normalize_to_first_camera(p)
        _, sim_g = normalize_to_first_camera(g)
        sim = sim_g.inverse().compose(sim_p)
    elif align in ("umeyama", "umeyama_axes"):
        if p.shape[0] < 3:
            raise ValueError(f"Umeyama Sim(3) alignment needs >= 3 views, got {p.shape[0]}; "
                             "use align='first_camera'")
        sim = _umeyama_poses(p, g, axes=align == "umeyama_axes")[0]
    else:
        raise ValueError(f"align must be one of {ALIGNS}, got {align!r}")
    return sim.apply_w2c(p), sim


def degeneracy(w2c: Tensor) -> str | None:
    """"collinear" / "planar" when the camera centres are (nearly) so, else None (float64)."""
    c = camera_centers(w2c.double())
    sv = torch.linalg.svdvals(c - c.mean(0))
    if float(sv[0]) <= 0:
        return "coincident"
    if float(sv[1] / sv[0]) < DEGENERATE_RATIO:
        return "collinear"
    if float(sv[2] / sv[0]) < DEGENERATE_RATIO:
        return "planar"
    return None


DEGENERATE_RATIO = 1e-2


def _umeyama_poses(p: Tensor, g: Tensor, axes: bool = False) -> tuple[Sim3, str]:
    """Umeyama Sim(3) on the centres, with each camera's axes added when the centres are degenerate
    (or always, ``axes``)."""
    cp, cg = camera_centers(p), camera_centers(g)
    kind = degeneracy(g)
    if kind is None and not axes:
        return umeyama(cp, cg, with_scale=True), "centres"
    sp = (cp - cp.mean(0)).norm(dim=-1).pow(2).mean().sqrt()
    sg = (cg - cg.mean(0)).norm(dim=-1).pow(2).mean().sqrt()
    if float(sp) <= 0 or float(sg) <= 0:
        raise ValueError("Umeyama alignment: the camera centres all coincide; use align='first_camera'")
    # world directions of each camera's x, y, z axes: the rows of its rotation
    ap = cp[:, None, :] + sp * p[:, :3, :3]
    ag = cg[:, None, :] + sg * g[:, :3, :3]
    src = torch.cat([cp, ap.reshape(-1, 3)])
    dst = torch.cat([cg, ag.reshape(-1, 3)])
    why = "always" if kind is None else f"ground-truth centres {kind}"
    return umeyama(src, dst, with_scale=True), f"centres + camera axes ({why})"


def pose_errors(pred: Tensor | Cameras, gt: Tensor | Cameras, *, align: str = "umeyama") -> dict:
    """Rotation and translation errors after ``align`` (see the module docstring).

    Returns ``rot_err_deg`` and ``trans_err`` as ``{"mean", "max"}`` dicts of floats, the per-view
    lists ``rot_err_deg_per_view`` / ``trans_err_per_view``, ``align``, the alignment ``scale`` and,
    for ``"umeyama"``, ``align_note`` (what the fit used: centres, or centres + camera axes).
    """
    aligned, sim = align_poses(pred, gt, align)
    g = _as_w2c("ground-truth poses", gt).to(aligned.device)
    rot = rotation_angle_deg(aligned[:, :3, :3], g[:, :3, :3])
    trans = (camera_centers(aligned) - camera_centers(g)).norm(dim=-1)
    return {
        "rot_err_deg": {"mean": float(rot.mean()), "max": float(rot.max())},
        "trans_err": {"mean": float(trans.mean()), "max": float(trans.max())},
        "rot_err_deg_per_view": rot.tolist(),
        "trans_err_per_view": trans.tolist(),
        "align": align,
        "scale": float(sim.s),
        **({"align_note": _umeyama_poses(_as_w2c("predicted poses", pred).to(g.device), g,
                                         axes=align == "umeyama_axes")[1]}
           if align in ("umeyama", "umeyama_axes") else {}),
    }
