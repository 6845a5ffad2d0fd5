"""``voxeltto render --size WxH / --scale F``: any output size, the intrinsics scaled with it."""

# ruff: noqa: F811 (the fixtures come from test_reliability, by name)
from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from test_reliability import _fast_render, cli, data, good_output, one_line_user_error, views  # noqa: F401


def _png(p):
    return np.asarray(Image.open(p).convert("RGB"), dtype=np.float64) / 255


def test_render_at_twice_the_size_is_the_same_picture(good_output, tmp_path, capsys):
    base = ["render", "--scene", good_output, "--renderer", "R", "--quiet"]
    rc, _, err = cli([*base, "--out", tmp_path / "x1"], capsys)
    assert rc == 0, err
    rc, out, err = cli(["render", "--scene", good_output, "--renderer", "R", "--quiet", "--scale", "2",
                        "--out", tmp_path / "x2"], capsys)
    assert rc == 0, err
    one, two = _png(tmp_path / "x1" / "f0.png"), _png(tmp_path / "x2" / "f0.png")
    assert two.shape == (2 * one.shape[0], 2 * one.shape[1], 3) and f"{two.shape[1]}x{two.shape[0]}" in out
    pooled = torch.nn.functional.avg_pool2d(torch.from_numpy(two).permute(2, 0, 1)[None], 2)[0]
    mse = float(((pooled.permute(1, 2, 0).numpy() - one) ** 2).mean())
    assert mse > 0 and -10 * np.log10(mse) > 25, mse  # the same view, sampled twice as densely
    rc, _, err = cli(["render", "--scene", good_output, "--quiet", "--size", "200x100", "--out",
                      tmp_path / "wh"], capsys)
    assert rc == 0, err
    assert _png(tmp_path / "wh" / "f0.png").shape == (100, 200, 3)


@pytest.mark.parametrize("flags", [["--size", "12x100"], ["--size", "wide"], ["--scale", "0"],
                                   ["--scale", "1000"], ["--scale", "0.001"]])
def test_bad_sizes_are_one_line_and_write_nothing(good_output, tmp_path, capsys, flags):
    rc, _, err = cli(["render", "--scene", good_output, "--quiet", *flags, "--out", tmp_path / "o"], capsys)
    one_line_user_error(rc, err, [flags[0]])
    assert not (tmp_path / "o").exists()
