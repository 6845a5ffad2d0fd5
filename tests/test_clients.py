"""voxeltto's compressed exports read by a real client: PlayCanvas's splat-transform (npm, pinned in
``tests/clients/package-lock.json``) converts our SPZ and compressed PLY back to a plain PLY, which
the project's R renderer must draw as the original scene (>= 40 dB); and our file must be no larger
than 1.2x splat-transform's own encoding of the same scene. Node and npm come from the machine
(skipped, naming the install, where they are absent); ``npm ci`` runs once per checkout."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import torch

CLIENTS = Path(__file__).parent / "clients"
TOOL = CLIENTS / "node_modules" / ".bin" / "splat-transform"


@pytest.fixture(scope="module")
def splat_transform():
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("Node.js and npm are needed for the client tests: apt-get install -y nodejs npm")
    if not TOOL.exists():
        p = subprocess.run(["npm", "ci", "--no-audit", "--no-fund", "--ignore-scripts"], cwd=CLIENTS,
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
    return TOOL


def _convert(tool, src, dst):
    p = subprocess.run([str(tool), "-w", str(src), str(dst)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    return dst


@pytest.fixture(scope="module")
def scene():
    """A real reconstruction: the bundled tiny model on a procedural room (SH degree 2)."""
    from voxeltto.data import procedural_views
    from voxeltto.pipeline import ReconstructOptions, reconstruct

    v = procedural_views(21, n_views=4, height=84, width=112, kind="room")
    v.meta["has_cameras"] = True
    rec = reconstruct(v, ReconstructOptions(preset="tiny", tto_steps=2, progress=False))
    return rec.gaussians, rec.cameras


@pytest.mark.parametrize("fmt", ["spz", "compressed.ply"])
def test_compressed_exports_are_read_back_by_splat_transform(splat_transform, scene, tmp_path, fmt):
    from voxeltto.io.compressed_ply import write_compressed_ply
    from voxeltto.io.ply import read_ply, write_ply
    from voxeltto.io.spz import write_spz
    from voxeltto.metrics import psnr
    from voxeltto.pipeline import render_views

    g, cams = scene
    assert g.sh_degree == 2 and len(g) > 10_000
    write = {"spz": write_spz, "compressed.ply": write_compressed_ply}[fmt]
    ours = write(tmp_path / f"ours.{fmt}", g)
    back = read_ply(_convert(splat_transform, ours, tmp_path / "back.ply"))
    assert len(back) == len(g) and back.sh_degree == 2
    if fmt == "spz":  # order kept; 24-bit fixed point
        torch.testing.assert_close(back.means, g.means, atol=2.0 ** -10, rtol=0)
    ref, _, _ = render_views(g, cams, "R")
    got, _, _ = render_views(back, cams, "R")
    db = float(psnr(got, ref, reduction="mean"))
    assert db >= 40.0, db
    theirs = _convert(splat_transform, write_ply(tmp_path / "scene.ply", g), tmp_path / f"theirs.{fmt}")
    ratio = ours.stat().st_size / theirs.stat().st_size
    assert ratio <= 1.2, (ours.stat().st_size, theirs.stat().st_size)


def test_spz_header_and_quantisation(tmp_path):
    """The layout by hand on three Gaussians: header fields, fixed-point positions, alphas, the
    colour scale, log scales and the smallest-three rotation."""
    import gzip
    import math

    import numpy as np

    from voxeltto.core import Gaussians
    from voxeltto.io.spz import gaussians_to_spz_bytes

    q = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [math.cos(0.3), 0, 0, -math.sin(0.3)]])
    g = Gaussians(torch.tensor([[0.5, -1.0, 2.0], [0, 0, 0], [-3.0, 0.25, 1.0]]), q,
                  torch.tensor([[1.0, math.exp(-2), math.exp(-10)]] * 3), torch.tensor([1.0, 0.5, 0.0]),
                  torch.zeros(3, 1, 3))
    raw = gzip.decompress(gaussians_to_spz_bytes(g))
    magic, version, n = np.frombuffer(raw[:12], "<u4")
    assert (magic, version, n) == (0x5053474E, 3, 3) and raw[12] == 0 and raw[13] == 16
    pos = np.frombuffer(raw[16:16 + 27], np.uint8).reshape(3, 3, 3).astype(np.int64)
    v = pos[..., 0] | pos[..., 1] << 8 | pos[..., 2] << 16
    v = np.where(v & 0x800000, v - (1 << 24), v)
    assert (v == np.rint(g.means.numpy() * 65536)).all()
    o = 16 + 27
    assert list(raw[o:o + 3]) == [255, 128, 0]  # alphas
    assert list(raw[o + 3:o + 6]) == [128, 128, 128]  # f_dc = 0 -> 0.5
    assert list(raw[o + 12:o + 15]) == [160, 128, 0]  # 16 (log s + 10) for log s = 0, -2, -10
    rot = np.frombuffer(raw[o + 21:o + 33], "<u4")
    assert rot[0] >> 30 == 3 and rot[0] & 0x3FFFFFFF == 0  # identity: w largest, the rest zero
    assert rot[1] >> 30 == 0  # x largest
    largest, z = rot[2] >> 30, rot[2] & 0x3FF  # (w, z) = (cos .3, -sin .3): w largest, z negative
    assert largest == 3 and z >> 9 == 1 and abs((z & 511) / 511 * math.sqrt(0.5) - math.sin(0.3)) < 2e-3
    assert len(raw) == o + 33  # degree 0: no SH block
