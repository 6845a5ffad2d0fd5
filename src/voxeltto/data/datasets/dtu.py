"""DTU MVS (Aanaes et al., IJCV 2016) in the IDR/NeuS layout, plus the official evaluation data.

Scenes (IDR, Yariv et al. 2020; NeuS, Wang et al. 2021 use the same with cameras_sphere.npz)::

    <root>/dtu_scan24/image/000000.png
    <root>/dtu_scan24/mask/000.png                  object masks (any channel > 127 = object)
    <root>/dtu_scan24/cameras.npz                   world_mat_<i> = K [R | t] as 4x4 (last row
                                                    0 0 0 1) in DTU world units (mm), and
                                                    scale_mat_<i> (normalised -> world)

IDR/NeuS decompose ``world_mat @ scale_mat`` into K and pose and put pixel centres at integer
coordinates, so the principal point moves by +0.5 into our convention. ``normalized=False``
(default) keeps DTU's world (mm, what the Chamfer evaluation uses); ``True`` applies scale_mat
as IDR/NeuS do (``meta["scale_mat"]`` always holds it). No depth.

Evaluation data (``SampleSet.zip`` + ``Points.zip`` from the DTU site), for Chamfer distance::

    <eval_root>/Points/stl/stl024_total.ply         reference points (mm)
    <eval_root>/ObsMask/ObsMask24_10.mat            ObsMask (bool grid), BB (2x3), Res
    <eval_root>/ObsMask/Plane24.mat                 P (4,): ground plane a x + b y + c z + d
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import numpy as np
import torch

from voxeltto.core.errors import InputError, InputNotFoundError
from voxeltto.io.images import load_image, save_image

from ..inputs import assemble_views
from ..views import Views
from ._common import to_np
from .base import SceneDataset, register_dataset

__all__ = ["DTU", "write_dtu_copy", "decompose_projection", "DTUEvaluation", "write_dtu_eval_copy"]


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3) with K[2, 2] = 1 and positive focals, w2c (4, 4)) of a 3x4 projection K [R | t]."""
    P = np.asarray(P, dtype=np.float64)[:3, :4]
    M = P[:, :3]
    if not np.isfinite(P).all() or abs(np.linalg.det(M)) < 1e-12:
        raise InputError("projection matrix is singular or non-finite")
    if np.linalg.det(M) < 0:  # P is defined up to scale, including its sign
        P, M = -P, -M
    # RQ decomposition via QR of the row-reversed transpose
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    S = np.diag(np.sign(np.diag(K)))  # make the focals positive
    K, R = K @ S, S @ R
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, t
    return K, w2c


@register_dataset
class DTU(SceneDataset):
    name = "dtu"
    frame_gap = (2, 12)  # 49 views around the object
    has_depth = False

    def __init__(self, root, normalized: bool = False, cameras_file: str | None = None) -> None:
        super().__init__(root)
        self.normalized = normalized
        self.cameras_file = cameras_file

    def scenes(self) -> list[str]:
        return sorted(
            (p.name for p in self.root.iterdir() if (p / "image").is_dir()),
            key=lambda s: int(re.sub(r"\D", "", s) or 0),
        )

    def frames(self, scene: str) -> list[str]:
        self._check_scene(scene)
        return sorted(p.stem for p in (self.root / scene / "image").glob("*.png"))

    def _cameras(self, scene: str) -> tuple[Path, dict]:
        d = self.root / scene
        for name in [self.cameras_file] if self.cameras_file else ["cameras.npz", "cameras_sphere.npz"]:
            p = d / name
            if p.is_file():
                try:
                    with np.load(p, allow_pickle=False) as z:
                        return p, {k: np.asarray(z[k]) for k in z.files}
                except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
                    raise InputError(f"{p}: unreadable cameras file ({e})") from e
        raise InputError(f"dtu: {d} has no cameras.npz / cameras_sphere.npz")

    def load(self, scene: str, indices=None, *, load_depth: bool = True) -> Views:
        stems = self.frames(scene)
        idx = self._pick(len(stems), indices, f"dtu/{scene}")
        path, cams = self._cameras(scene)
        imgs, Ks, w2cs, masks, scale_mats = [], [], [], [], []
        for i in idx:
            k = int(stems[i])
            wm, sm = cams.get(f"world_mat_{k}"), cams.get(f"scale_mat_{k}", np.eye(4))
            if wm is None:
                raise InputError(f"{path}: no world_mat_{k} for image {stems[i]}.png")
            if wm.shape not in ((4, 4), (3, 4)) or sm.shape != (4, 4):
                raise InputError(f"{path}: world_mat_{k} / scale_mat_{k} have shapes {wm.shape} / {sm.shape}")
            P = wm[:3, :4] @ sm if self.normalized else wm[:3, :4]
            try:
                K, w2c = decompose_projection(P)
            except ValueError as e:
                raise InputError(f"{path}: world_mat_{k}: {e}") from e
            K[0, 2] += 0.5
            K[1, 2] += 0.5
            imgs.append(load_image(self.root / scene / "image" / f"{stems[i]}.png"))
            Ks.append(torch.from_numpy(K))
            w2cs.append(torch.from_numpy(w2c))
            scale_mats.append(sm.tolist())
            mp = self.root / scene / "mask" / f"{k:03d}.png"
            masks.append(load_image(mp, background=0.0).amax(0) > 0.5 if mp.is_file() else None)
        has_m = all(m is not None for m in masks)
        meta = {
            "dataset": self.name,
            "scene": scene,
            "normalized": self.normalized,
            "scale_mat": scale_mats[0],
            "units": "normalised" if self.normalized else "mm",
        }
        return assemble_views(
            imgs, Ks, w2cs, [stems[i] for i in idx], masks=masks if has_m else None, meta=meta
        )


def write_dtu_copy(
    views: Views,
    root: str | Path,
    scan: int = 24,
    *,
    masks: torch.Tensor | None = None,
    scale_mat: np.ndarray | None = None,
    cameras_file: str = "cameras.npz",
) -> Path:
    """Write ``views`` in the IDR layout; world_mat = K' [R | t] with K' shifted to IDR's pixel
    convention and multiplied by an arbitrary positive scale (as real files are)."""
    d = Path(root) / f"dtu_scan{scan}"
    K, w2c = to_np(views.cameras.K), to_np(views.cameras.w2c)
    sm = np.eye(4) if scale_mat is None else np.asarray(scale_mat, dtype=np.float64)
    out = {}
    for i in range(len(views)):
        save_image(d / "image" / f"{i:06d}.png", views.images[i])
        if masks is not None:
            save_image(d / "mask" / f"{i:03d}.png", masks[i].float()[None].expand(3, -1, -1))
        k = K[i].copy()
        k[0, 2] -= 0.5
        k[1, 2] -= 0.5
        wm = np.eye(4)
        wm[:3, :4] = 3.7 * (k @ w2c[i, :3, :4])
        # stored matrices apply to normalised points: world_mat @ scale_mat must give P_world @ scale_mat
        out[f"world_mat_{i}"] = wm
        out[f"scale_mat_{i}"] = sm
    d.mkdir(parents=True, exist_ok=True)
    np.savez(d / cameras_file, **out)
    return d


class DTUEvaluation:
    """The official DTU evaluation data under ``root`` (the "MVS Data" folder or a parent of it)."""

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        for cand in (root, root / "MVS Data", root / "SampleSet" / "MVS Data"):
            if (cand / "ObsMask").is_dir():
                self.root = cand
                break
        else:
            raise InputError(f"dtu eval: no ObsMask/ folder under {root} (expected the 'MVS Data' layout)")

    def load(self, scan: int) -> dict:
        """{"points": (P, 3) float64 mm, "obs_mask": bool grid, "bb": (2, 3), "res": float, "plane": (4,)}."""
        from plyfile import PlyData
        from scipy.io import loadmat

        ply = self.root / "Points" / "stl" / f"stl{scan:03d}_total.ply"
        if not ply.is_file():
            raise InputNotFoundError(f"dtu eval: {ply} not found")
        try:
            v = PlyData.read(str(ply))["vertex"]
            pts = np.stack([np.asarray(v["x"]), np.asarray(v["y"]), np.asarray(v["z"])], -1).astype(
                np.float64
            )
        except Exception as e:  # plyfile raises several types on malformed files
            raise InputError(f"{ply}: unreadable PLY ({type(e).__name__}: {e})") from e
        om = self.root / "ObsMask" / f"ObsMask{scan}_10.mat"
        pl = self.root / "ObsMask" / f"Plane{scan}.mat"
        try:
            m = loadmat(str(om))
            p = loadmat(str(pl))
            obs, bb, res, plane = (
                m["ObsMask"].astype(bool),
                np.asarray(m["BB"], np.float64),
                float(np.asarray(m["Res"]).reshape(-1)[0]),
                np.asarray(p["P"], np.float64).reshape(-1),
            )
        except FileNotFoundError as e:
            raise InputNotFoundError(f"dtu eval: {e.filename} not found") from e
        except (KeyError, ValueError, TypeError, IndexError, OSError) as e:
            raise InputError(
                f"dtu eval scan {scan}: malformed ObsMask/Plane .mat ({type(e).__name__}: {e})"
            ) from e
        if bb.shape != (2, 3) or plane.shape != (4,) or obs.ndim != 3:
            raise InputError(f"dtu eval scan {scan}: BB must be 2x3, P 4 values and ObsMask 3-D")
        return {"points": pts, "obs_mask": obs, "bb": bb, "res": res, "plane": plane}


def write_dtu_eval_copy(
    root: str | Path,
    scan: int,
    points: np.ndarray,
    obs_mask: np.ndarray,
    bb: np.ndarray,
    res: float,
    plane: np.ndarray,
) -> Path:
    """Write evaluation data in the official layout under ``root`` / "MVS Data"."""
    from plyfile import PlyData, PlyElement
    from scipy.io import savemat

    d = Path(root) / "MVS Data"
    (d / "Points" / "stl").mkdir(parents=True, exist_ok=True)
    (d / "ObsMask").mkdir(parents=True, exist_ok=True)
    v = np.zeros(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    v["x"], v["y"], v["z"] = points[:, 0], points[:, 1], points[:, 2]
    PlyData([PlyElement.describe(v, "vertex")], text=False).write(
        str(d / "Points" / "stl" / f"stl{scan:03d}_total.ply")
    )
    savemat(
        str(d / "ObsMask" / f"ObsMask{scan}_10.mat"),
        {"ObsMask": obs_mask.astype(np.uint8), "BB": bb, "Res": np.array([[res]])},
    )
    savemat(str(d / "ObsMask" / f"Plane{scan}.mat"), {"P": np.asarray(plane, np.float64).reshape(4, 1)})
    return d
