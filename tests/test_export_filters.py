"""``voxeltto export`` filters: crop, opacity cut, confidence percentile, a Gaussian budget.

The scene is hand-made (known opacities, scales, confidences, positions), so every count is
known in advance; the CLI runs on a scene folder written as ``reconstruct`` writes one.
"""

# ruff: noqa: F811 (the fixtures come from test_reliability, by name)
from __future__ import annotations

import numpy as np
import pytest
import torch

from test_reliability import _fast_render, cli, data, good_output, one_line_user_error, views  # noqa: F401
from voxeltto.core import Gaussians
from voxeltto.io.exports import ExportFilter
from voxeltto.io.ply import read_confidence, read_ply, read_ply_raw, write_ply

N = 100


def _scene():
    i = torch.arange(N, dtype=torch.float32)
    means = torch.stack([i / 10, torch.zeros(N), torch.full((N,), 2.0)], -1)  # x = 0.0 .. 9.9
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(N, 1)
    scales = torch.full((N, 3), 0.05)
    scales[:, 0] = 0.01 * (i + 1)  # volume grows with i
    opac = (i + 1) / N  # 0.01 .. 1.00
    sh = torch.full((N, 1, 3), 0.2)
    conf = torch.flip(i, [0]) + 1.0  # N .. 1: the last Gaussians are the least confident
    return Gaussians(means, quats, scales, opac, sh), conf


def test_each_filter_keeps_what_it_says():
    g, conf = _scene()
    _, c = ExportFilter(crop=(0.95, -1, 0, 5.05, 1, 3)).apply(g)  # x in [0.95, 5.05]: i = 10..50
    assert c == [("all", N), ("crop", 41)]
    kept, c = ExportFilter(min_opacity=0.5).apply(g)
    assert c[-1] == ("min_opacity", 51) and float(kept.opacities.min()) >= 0.5
    kept, c = ExportFilter(conf_percentile=30).apply(g, conf)  # cut 1 + 0.3 * 99 = 30.7: keeps 31..100
    assert c[-1] == ("conf_percentile", 70) and float(kept.means[:, 0].max()) == pytest.approx(6.9)
    kept, c = ExportFilter(max_gaussians=7).apply(g)  # opacity x volume grows with i: the last 7
    assert c[-1] == ("max_gaussians", 7)
    assert sorted(kept.means[:, 0].tolist()) == pytest.approx([9.3, 9.4, 9.5, 9.6, 9.7, 9.8, 9.9])
    kept, c = ExportFilter(crop=(0, -1, 0, 5.05, 1, 3), min_opacity=0.2, max_gaussians=10).apply(g)
    assert [n for _, n in c] == [N, 51, 32, 10]  # in order: crop 0..50, then >= 0.2 (19..50), then 10
    assert sorted(kept.means[:, 0].tolist()) == pytest.approx([x / 10 for x in range(41, 51)])


@pytest.mark.parametrize("bad", [dict(min_opacity=1.5), dict(conf_percentile=100), dict(max_gaussians=0),
                                 dict(crop=(0, 0, 0, 0, 1, 1))])
def test_bad_filter_values_are_user_errors(bad):
    from voxeltto.core.errors import InputError

    with pytest.raises(InputError):
        ExportFilter(**bad)


def test_confidence_round_trips_through_scene_ply(tmp_path):
    g, conf = _scene()
    write_ply(tmp_path / "s.ply", g, extra={"confidence": conf})
    assert torch.equal(read_confidence(tmp_path / "s.ply"), conf)
    assert list(read_ply_raw(tmp_path / "s.ply"))[-1] == "confidence"
    assert len(read_ply(tmp_path / "s.ply")) == N  # a 3DGS reader skips the extra property
    write_ply(tmp_path / "t.ply", g)
    assert read_confidence(tmp_path / "t.ply") is None


def test_reconstruct_stores_voxel_confidence_and_the_cli_filters_every_format(good_output, tmp_path, capsys):
    conf = read_confidence(good_output / "scene.ply")
    g = read_ply(good_output / "scene.ply")
    assert conf is not None and len(conf) == len(g) and float(conf.min()) > 0
    assert torch.equal(conf[0::2], conf[1::2])  # two Gaussians per voxel, one confidence
    cut = float(np.percentile(conf.numpy(), 50))
    expect = int((conf >= cut).sum())
    for fmt, out in (("ply", "a.ply"), ("splat", "a.splat"), ("glb-points", "a.glb"), ("colmap", "cm")):
        rc, text, err = cli(["export", "--scene", good_output, "--format", fmt, "--conf-percentile", "50",
                             "--out", tmp_path / out], capsys)
        assert rc == 0, err
        assert f"{len(g):,} in the scene; after conf-percentile {expect:,}" in text, text
    assert len(read_ply(tmp_path / "a.ply")) == expect
    rc, text, err = cli(["export", "--scene", good_output, "--format", "ply", "--max-gaussians", "5",
                         "--min-opacity", "0", "--out", tmp_path / "b.ply"], capsys)
    assert rc == 0 and len(read_ply(tmp_path / "b.ply")) == 5, err
    rc, _, err = cli(["export", "--scene", good_output, "--format", "ply", "--crop", "1,1,1", "--out",
                      tmp_path / "c.ply"], capsys)
    one_line_user_error(rc, err, ["--crop", "six numbers"])
    rc, _, err = cli(["export", "--scene", good_output, "--format", "ply", "--crop", "9,9,9,10,10,10",
                      "--out", tmp_path / "d.ply"], capsys)
    one_line_user_error(rc, err, ["keep no Gaussian", "--crop"])
    assert not (tmp_path / "c.ply").exists() and not (tmp_path / "d.ply").exists()
