"""The fused grid and the decoded scene on disk: a long sequence's voxels in memory one tile at a time.

    grid = SpilledGrid(folder / "grid", voxel_size, tile_size=128)
    for cloud in clouds:                       # as VoxelAccumulator.add, window by window
        grid.add(cloud)
    scene = decode_spilled(head, grid, folder / "scene")   # SceneOnDisk: the Gaussians, tile by tile
    g = scene.load()                                        # Gaussians, when the caller wants them

A :class:`~voxeltto.head.voxelize.VoxelAccumulator` holds the whole grid's sums, and
:func:`~voxeltto.head.tiling.refine_decode_tiled` holds every decoded Gaussian at once: both grow
with the views of a long sequence, whose voxels hardly fuse at the paper's 0.002 (each view adds
its own). Here neither is in memory whole.

Buckets. Space is cut into the cubes of :mod:`voxeltto.head.tiling` (S = ``tile_size`` voxels per
side, absolute grid). Each :meth:`SpilledGrid.add` reduces its points exactly as the accumulator
does (sort, float64 segment sums, min, count), keeps them in an in-memory buffer of at most
``buffer_voxels`` voxels, and when the buffer is full writes its state bucket by bucket, one part
file per bucket. :meth:`SpilledGrid.finish` merges each bucket's parts in the order they were
written, so every voxel's sums are those of the accumulator up to the float64 summation order
(the same points, regrouped at the flushes; with ``buffer_voxels=0`` every add flushes and the
sums are the accumulator's bit for bit), keeps the bucket's voxels (float32, as
:meth:`VoxelAccumulator.result` gives them: half the float64 sums) and pushes, from each bucket,
the voxels that lie in
the halo box of each of its 26 neighbours (``halo <= S``: no farther bucket can reach) into that
neighbour's halo file.

Decoding. :func:`decode_spilled` takes the buckets in lexicographic order: the bucket's own voxels
and its halo, sorted by voxel key, are the members of that tile as
:func:`~voxeltto.head.tiling.iter_tiles` finds them, so the U-Net runs on the same inputs in the
same row order as ``refine_decode_tiled(head, voxels, tile_size=S)``; its own rows are decoded and
appended to the :class:`SceneOnDisk`; a bucket with more members than ``max_voxels`` (many views
observing it densely) runs in aligned sub-tiles of the bucket's own voxels, each with its halo cut
from the bucket's members. The Gaussians come out in bucket order (the untiled call's
are in voxel-key order); each carries its voxel's key and child index, so the two can be matched
(the tests do, and find them equal). Memory: one bucket, its halo and its run.

Files (under the caller's folder, which the caller creates and removes): ``.npz`` archives of
numeric arrays (``allow_pickle=False``) for the grid; raw little-endian float32 / int64 rows, one
file per field, for the scene, described by ``scene.json``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from voxeltto.core.gaussians import Gaussians

from .lift import PointCloud
from .voxelize import VoxelAccumulator, Voxels, decode_keys, voxel_keys

__all__ = ["SceneOnDisk", "SpilledGrid", "decode_spilled"]

_FIELDS = ("keys", "sums", "mins", "counts")


def _bucket_name(b: tuple[int, int, int]) -> str:
    return "b_" + "_".join(str(x) for x in b)


def _save(path: Path, **arrays: Tensor) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{k: v.cpu().numpy() for k, v in arrays.items()})
    os.replace(tmp, path)


def _voxel_arrays(v: Voxels) -> dict[str, Tensor]:
    out = {"coords": v.coords, "centers": v.centers, "colors": v.colors, "feats": v.feats, "conf": v.conf,
           "weight_sum": v.weight_sum, "counts": v.counts}
    if v.footprint is not None:
        out["footprint"] = v.footprint
    return out


def _load(path: Path) -> dict[str, Tensor]:
    with np.load(path, allow_pickle=False) as z:
        return {k: torch.from_numpy(z[k]) for k in z.files}


class SpilledGrid:
    """:class:`~voxeltto.head.voxelize.VoxelAccumulator` with its state on disk (module doc).

    folder: an empty or new folder of the caller's; voxel_size as the accumulator's; tile_size:
    the bucket side S in voxels (the U-Net tiles of :func:`decode_spilled`: a multiple of the
    U-Net's coarsest stride, at least its halo); buffer_voxels: voxels summed in memory between
    writes (0: write at every add).
    """

    def __init__(self, folder: str | os.PathLike, voxel_size: float, tile_size: int = 128, *,
                 buffer_voxels: int = 200_000, accum_dtype: torch.dtype = torch.float64) -> None:
        if int(tile_size) != tile_size or tile_size < 1:
            raise ValueError(f"tile_size must be a positive integer, got {tile_size}")
        if buffer_voxels < 0:
            raise ValueError(f"buffer_voxels must be >= 0, got {buffer_voxels}")
        self.dir = Path(folder)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.voxel_size, self.tile_size = float(voxel_size), int(tile_size)
        self.buffer_voxels, self.accum_dtype = int(buffer_voxels), accum_dtype
        self._buf = VoxelAccumulator(voxel_size, accum_dtype=accum_dtype)
        self.parts: dict[tuple[int, int, int], int] = {}  # bucket -> parts written
        self.layout: tuple[int, bool, torch.dtype] | None = None  # feat_dim, has_fp, dtype of the first cloud
        self.halo: int | None = None  # set by finish
        self.num_voxels: int | None = None  # set by finish

    def add(self, cloud: PointCloud) -> None:
        """Add one chunk of lifted points (as :meth:`VoxelAccumulator.add`)."""
        if self.halo is not None:
            raise RuntimeError("the grid is finished; no more points can be added")
        self._buf.add(cloud)
        if self.layout is None and self._buf.feat_dim is not None:
            self.layout = (self._buf.feat_dim, bool(self._buf.has_fp), self._buf.out_dtype)
        if self._buf.num_voxels > self.buffer_voxels:
            self._flush()

    def _flush(self) -> None:
        buf = self._buf
        if buf.keys is not None:
            b = torch.div(decode_keys(buf.keys), self.tile_size, rounding_mode="floor")
            uniq, inv = torch.unique(b, dim=0, return_inverse=True)
            order = torch.argsort(inv, stable=True)  # grouped by bucket, key order kept inside
            starts = torch.cumsum(torch.bincount(inv, minlength=len(uniq)), 0).tolist()
            a = 0
            for j, e in enumerate(starts):
                rows = order[a:e]
                key = tuple(int(x) for x in uniq[j])
                n = self.parts.get(key, 0)
                d = self.dir / _bucket_name(key)
                d.mkdir(exist_ok=True)
                _save(d / f"part_{n:06d}.npz", keys=buf.keys[rows], sums=buf.sums[rows], mins=buf.mins[rows],
                      counts=buf.counts[rows])
                self.parts[key] = n + 1
                a = e
        fresh = VoxelAccumulator(self.voxel_size, accum_dtype=self.accum_dtype)
        fresh.feat_dim, fresh.has_fp = buf.feat_dim, buf.has_fp
        fresh.out_dtype, fresh.device = buf.out_dtype, buf.device
        self._buf = fresh  # keeps the layout checks of the first chunk

    def _state(self, parts: list[dict[str, Tensor]]) -> VoxelAccumulator:
        acc = VoxelAccumulator(self.voxel_size, accum_dtype=self.accum_dtype)
        acc.feat_dim, acc.has_fp, acc.out_dtype = self.layout
        acc.device = torch.device("cpu")
        for p in parts:
            acc._merge(p["keys"], p["sums"], p["mins"], p["counts"])
        return acc

    def finish(self, halo: int) -> None:
        """Write the last buffer, merge each bucket's parts and push the halos (``halo`` <= S voxels)."""
        if self.halo is not None:
            raise RuntimeError("the grid is finished already")
        if not 0 <= halo <= self.tile_size:
            raise ValueError(f"halo {halo} must be in 0..tile_size ({self.tile_size})")
        self._flush()
        S, total = self.tile_size, 0
        for key in sorted(self.parts):
            d = self.dir / _bucket_name(key)
            names = [d / f"part_{n:06d}.npz" for n in range(self.parts[key])]
            acc = self._state([_load(p) for p in names])
            v = acc.result()  # the bucket's voxels, float32: what decoding reads, half the float64 sums
            del acc
            _save(d / "own.npz", **_voxel_arrays(v))
            for p in names:
                p.unlink()
            total += len(v)
            if halo == 0:
                continue
            c = v.coords
            base = torch.tensor(key)
            for off in torch.cartesian_prod(*[torch.arange(-1, 2)] * 3):
                nb = base + off
                if not off.any() or tuple(int(x) for x in nb) not in self.parts:
                    continue
                inside = ((c >= nb * S - halo) & (c <= nb * S + S - 1 + halo)).all(1)
                if bool(inside.any()):
                    target = self.dir / _bucket_name(tuple(int(x) for x in nb))
                    _save(target / f"halo_{_bucket_name(key)}.npz",
                          **{f: t[inside] for f, t in _voxel_arrays(v).items()})
        self.halo, self.num_voxels = int(halo), total

    def buckets(self) -> list[tuple[int, int, int]]:
        return sorted(self.parts)

    def bucket_voxels(self, key: tuple[int, int, int]) -> tuple[Voxels, Voxels]:
        """(own voxels, own plus halo sorted by voxel key) of one finished bucket."""
        d = self.dir / _bucket_name(key)
        own = self._voxels(_load(d / "own.npz"))
        halos = sorted(d.glob("halo_*.npz"))
        if not halos:
            return own, own
        parts = [_voxel_arrays(own), *[_load(p) for p in halos]]
        cat = {f: torch.cat([p[f] for p in parts]) for f in parts[0]}
        del parts
        order = torch.argsort(voxel_keys(cat["coords"]))
        return own, self._voxels({f: t[order] for f, t in cat.items()})

    def _voxels(self, a: dict[str, Tensor]) -> Voxels:
        return Voxels(a["coords"], a["centers"], a["colors"], a["feats"], a["conf"], a["weight_sum"],
                      a["counts"], self.voxel_size, a.get("footprint"))


class SceneOnDisk:
    """Decoded Gaussians appended tile by tile to raw per-field files (module doc).

    Besides the Gaussians' fields: ``conf`` (the voxel confidence k_v of each Gaussian's voxel),
    ``key`` (its voxel's :func:`~voxeltto.head.voxelize.voxel_keys` key) and ``child``."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.dir = Path(folder)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.shapes: dict[str, list[int]] = {}
        self.dtypes: dict[str, str] = {}
        self.count = 0

    def append(self, g: Gaussians, conf: Tensor, key: Tensor, child: Tensor) -> None:
        rows = {"means": g.means, "quats": g.quats, "scales": g.scales, "opacities": g.opacities, "sh": g.sh,
                "conf": conf, "key": key, "child": child}
        for name, t in rows.items():
            a = t.detach().cpu().contiguous().numpy()
            if name not in self.shapes:
                self.shapes[name], self.dtypes[name] = list(a.shape[1:]), a.dtype.str
            elif list(a.shape[1:]) != self.shapes[name] or a.dtype.str != self.dtypes[name]:
                raise ValueError(f"{name}: rows of {a.dtype}{a.shape[1:]} after {self.dtypes[name]}"
                                 f"{self.shapes[name]}")
            with open(self.dir / f"{name}.bin", "ab") as f:
                f.write(a.tobytes())
        self.count += len(g.means)
        with open(self.dir / "scene.json", "w") as f:
            json.dump({"count": self.count, "shapes": self.shapes, "dtypes": self.dtypes}, f)

    def __len__(self) -> int:
        return self.count

    def field(self, name: str) -> Tensor:
        """One field of every Gaussian, read into memory."""
        if name not in self.shapes:
            raise KeyError(f"no field {name!r} (nothing appended, or not one of {sorted(self.shapes)})")
        a = np.fromfile(self.dir / f"{name}.bin", dtype=np.dtype(self.dtypes[name]))
        return torch.from_numpy(a.reshape(self.count, *self.shapes[name]))

    def load(self) -> Gaussians:
        """The whole scene in memory."""
        return Gaussians(*(self.field(f) for f in ("means", "quats", "scales", "opacities", "sh")))


def _subset(v: Voxels, rows: Tensor) -> Voxels:
    return Voxels(v.coords[rows], v.centers[rows], v.colors[rows], v.feats[rows], v.conf[rows],
                  v.weight_sum[rows], v.counts[rows], v.voxel_size,
                  None if v.footprint is None else v.footprint[rows])


def _runs(grid: SpilledGrid, key, unet, max_voxels: int | None):
    """(members, rows of members to decode) of one bucket: the whole bucket, or with more than
    ``max_voxels`` members, aligned sub-tiles of it (:func:`~voxeltto.head.tiling.plan_tile_size`),
    each with its own halo taken from the bucket's members. Exact: an own voxel's receptive field
    lies in the bucket's halo box, whose voxels the members hold (module doc)."""
    from .tiling import iter_tiles, plan_tile_size, unet_alignment, unet_halo

    own, members = grid.bucket_voxels(key)
    keys = voxel_keys(members.coords)
    mine = torch.isin(keys, voxel_keys(own.coords))
    del own
    if max_voxels is None or len(members) <= max_voxels:
        yield members, torch.nonzero(mine).reshape(-1)
        return
    halo = unet_halo(unet)
    size = plan_tile_size(members.coords, max_voxels, halo=halo, align=unet_alignment(unet))
    for t in iter_tiles(members.coords, size, unet_halo(unet, size)):
        take = mine[t.own]
        if bool(take.any()):
            sub = _subset(members, t.members)
            yield sub, t.own_pos[take]


def decode_spilled(head, grid: SpilledGrid, folder: str | os.PathLike, *, to_user=None,
                   levels: int | None = None, max_voxels: int | None = None) -> SceneOnDisk:
    """The U-Net and decoder on a finished :class:`SpilledGrid`, bucket by bucket (module doc),
    the Gaussians (``to_user``: a function applied to each tile's Gaussians, e.g. the head ->
    user frame map) appended to a :class:`SceneOnDisk` in ``folder``. ``max_voxels``: a bucket
    whose members (own plus halo) exceed it runs in aligned sub-tiles of at most that many, so a
    bucket that many views observe densely still runs within the budget."""
    from .head import voxel_inputs
    from .sparse import SparseTensor

    if grid.halo is None:
        raise RuntimeError("finish the grid first (SpilledGrid.finish(halo))")
    levels = max(8, head.unet.levels) if levels is None else levels
    scene = SceneOnDisk(folder)
    for key in grid.buckets():
        for members, rows in _runs(grid, key, head.unet, max_voxels):
            sub = SparseTensor.from_coords(voxel_inputs(members), members.coords,
                                           backend=head.cfg.unet.backend, levels=levels)
            feats = head.unet(sub).feats[rows]
            del sub
            v = _subset(members, rows)
            del members
            d = head.decoder(feats, v.centers, v.colors, v.voxel_size, v.footprint)
            g = d.gaussians if to_user is None else to_user(d.gaussians)
            scene.append(g, v.conf[d.voxel], voxel_keys(v.coords)[d.voxel], d.child)
            del feats, d, g, v
    return scene
