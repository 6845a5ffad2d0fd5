"""Video input: decoding (PyAV) against the frames that were encoded, the sharpest-frame selection,
clear errors for broken files, and ``reconstruct --video`` end to end (the tests encode the MP4s
from a procedural scene's frames with imageio-ffmpeg, a second FFmpeg binding)."""

# ruff: noqa: F811 (the fixtures come from test_reliability, by name)
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from test_reliability import _fast_render, cli, one_line_user_error  # noqa: F401

pytest.importorskip("av", reason="video input needs PyAV: pip install 'voxeltto[video]'")
iio = pytest.importorskip("imageio.v2", reason="the tests encode MP4s with imageio-ffmpeg")


def _frames(n=24, h=112, w=160):
    from voxeltto.data import procedural_views

    v = procedural_views(3, n_views=n, height=h, width=w, kind="room")
    return [(im.permute(1, 2, 0).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8) for im in v.images]


def _encode(path, frames, fps=12):
    w = iio.get_writer(str(path), fps=fps, codec="libx264", quality=9, macro_block_size=16,
                       ffmpeg_log_level="error")
    for f in frames:
        w.append_data(f)
    w.close()
    return path


def _blur(rgb, sigma):
    x = torch.from_numpy(rgb).permute(2, 0, 1)[:, None].float()
    r = int(3 * sigma) + 1
    k = torch.exp(-torch.arange(-r, r + 1.0) ** 2 / (2 * sigma ** 2))
    k = (k / k.sum())
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k[None, None, None])
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k[None, None, :, None])
    return x[:, 0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def test_decoded_frames_match_the_source_within_codec_error(tmp_path):
    from voxeltto.io.video import iter_frames, probe_video

    src = _frames()
    p = _encode(tmp_path / "a.mp4", src, fps=12)
    info = probe_video(p)
    assert (info.width, info.height) == (160, 112) and info.fps == pytest.approx(12)
    assert info.duration == pytest.approx(2.0, abs=0.1)
    got = list(iter_frames(p))
    assert [i for i, _, _ in got] == list(range(len(src)))
    assert np.allclose([t for _, t, _ in got], np.arange(len(src)) / 12, atol=1e-3)
    other = [f for f in iio.get_reader(str(p))]  # the same file through imageio-ffmpeg's ffmpeg

    def db(a, b):  # inf when identical
        with np.errstate(divide="ignore"):
            return -10 * np.log10(((a.astype(np.float64) - b) ** 2).mean() / 255 ** 2)

    assert len(other) == len(got)
    for (_, _, rgb), ref, oth in zip(got, src, other):
        assert db(rgb, ref) > 25  # the codec's own loss (4:2:0 chroma, fine procedural textures)
        assert db(rgb, oth) > 40  # the two decoders agree: the loss is the codec's, not ours


def test_sharpness_orders_a_frame_and_its_blurred_copies():
    from voxeltto.data.video import sharpness

    f = _frames(2, 224, 224)[0]
    s = [sharpness(x) for x in (f, _blur(f, 1.0), _blur(f, 2.0))]
    assert s[0] > s[1] > s[2] > 0, s


def test_selection_picks_the_sharp_frame_of_each_interval(tmp_path):
    """Four views, each shown for 4 frames of which 3 are blurred copies: at 3 fps of a 12 fps video
    (intervals of 4 frames), the sharp copy must be chosen in every interval."""
    from voxeltto.data.video import load_video_views

    rng = np.random.default_rng(0)
    base = _frames(4)
    frames, sharp = [], []
    for b in base:
        where = int(rng.integers(4))
        sharp.append(len(frames) + where)
        frames += [b if j == where else _blur(b, 1.5 + j % 2) for j in range(4)]
    views = load_video_views(_encode(tmp_path / "s.mp4", frames, fps=12), fps=3)
    kept = [f["index"] for f in views.meta["video"]["frames"]]
    assert kept == sharp
    assert views.names == [f"frame_{i:06d}.png" for i in sharp]
    assert len(views) == 4 and views.meta["has_cameras"] is False


def test_frames_spreads_n_frames_over_the_video(tmp_path):
    from voxeltto.data.video import load_video_views

    views = load_video_views(_encode(tmp_path / "a.mp4", _frames(24), fps=12), frames=6)
    ts = [f["t"] for f in views.meta["video"]["frames"]]
    assert len(ts) == 6 and all(k / 3 - 1e-6 <= t < (k + 1) / 3 for k, t in enumerate(ts)), ts


@pytest.mark.parametrize("content", [b"", b"\x00\x01 not a video at all " * 50])
def test_an_empty_or_corrupt_video_is_one_line(tmp_path, capsys, content):
    p = tmp_path / "bad.mp4"
    p.write_bytes(content)
    rc, _, err = cli(["reconstruct", "--weights", "random", "--quiet", "--video", p, "--fps", "2",
                      "--out", tmp_path / "o"], capsys)
    one_line_user_error(rc, err, ["bad.mp4"])
    assert not (tmp_path / "o").exists()


def test_a_truncated_video_is_one_line(tmp_path, capsys):
    p = _encode(tmp_path / "a.mp4", _frames(24), fps=12)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])
    rc, _, err = cli(["reconstruct", "--weights", "random", "--quiet", "--video", p, "--fps", "4",
                      "--out", tmp_path / "o"], capsys)
    assert rc in (0, 2), err  # a readable prefix reconstructs; anything else is one clear line
    if rc == 2:
        one_line_user_error(rc, err, ["a.mp4"])


def test_reconstruct_from_a_video(tmp_path, capsys):
    p = _encode(tmp_path / "clip.mp4", _frames(24), fps=12)
    rc, _, err = cli(["reconstruct", "--weights", "random", "--preset", "tiny", "--quiet", "--no-report",
                      "--video", p, "--fps", "2", "--out", tmp_path / "out"], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    v = s["video"]
    assert len(v["frames"]) == 4 == s["counts"]["views"]  # 2 s at 2 fps
    assert [f["name"] for f in v["frames"]] == s["views"]
    assert all(k / 2 <= f["t"] < (k + 1) / 2 for k, f in enumerate(v["frames"]))
    for flags, words in ((["--images", tmp_path, "--fps", "2"], ["--fps", "--video"]),
                         (["--video", p, "--fps", "0"], ["fps"])):
        rc, _, err = cli(["reconstruct", "--weights", "random", "--quiet", *flags, "--out", tmp_path / "o2"],
                         capsys)
        one_line_user_error(rc, err, words)
