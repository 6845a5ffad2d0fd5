"""Reading videos: frames with their time stamps, decoded one at a time (PyAV, FFmpeg's libraries).

Any container and codec FFmpeg reads (MP4/H.264 and HEVC from phones, MOV, MKV, WebM, ...).
:func:`iter_frames` yields ``(index, t, rgb)``: the frame's index in decode order, its
presentation time in seconds (from the stream's time base, so variable-frame-rate phone videos
keep their true times) and an (H, W, 3) uint8 array. Frames are decoded one at a time, so a long
video never sits in memory.

Why PyAV rather than imageio-ffmpeg (which the project uses to *write* MP4 fly-throughs): it
decodes in process and reports each frame's own presentation time, where imageio-ffmpeg pipes raw
frames out of an ``ffmpeg`` subprocess and knows only the nominal frame rate. Decode time is the
same (200 frames of 320x240 H.264: 0.78-0.81 s either way on this 2-core machine), and the wheel
with its FFmpeg libraries is 133 MB installed against imageio-ffmpeg's 165 MB binary.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from voxeltto.core.errors import InputError, InputNotFoundError

__all__ = ["VideoInfo", "iter_frames", "probe_video"]

_INSTALL = "pip install 'voxeltto[video]' (PyAV)"


@dataclass(frozen=True)
class VideoInfo:
    """What the container says: frame size, nominal frame rate, duration (s), frame count
    (None where the container does not say)."""

    width: int
    height: int
    fps: float | None
    duration: float | None
    frames: int | None


def _av():
    try:
        import av
    except ImportError:
        raise InputError(f"reading videos needs PyAV: {_INSTALL}") from None
    return av


def _open(path: Path):
    av = _av()
    if not path.is_file():
        raise InputNotFoundError(f"{path}: no such video file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty, not a video")
    try:
        c = av.open(str(path))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path}: not a readable video ({e})") from None
    if not c.streams.video:
        c.close()
        raise InputError(f"{path}: the file holds no video stream")
    return c


def probe_video(path: str | Path) -> VideoInfo:
    """The video's size, frame rate, duration and frame count, without decoding it."""
    path = Path(path)
    with _open(path) as c:
        s = c.streams.video[0]
        fps = float(s.average_rate) if s.average_rate else None
        dur = float(s.duration * s.time_base) if s.duration and s.time_base else \
            (c.duration / 1e6 if c.duration else None)
        return VideoInfo(int(s.codec_context.width), int(s.codec_context.height), fps, dur,
                         int(s.frames) if s.frames else None)


def iter_frames(path: str | Path) -> Iterator[tuple[int, float, np.ndarray]]:
    """(index, time in s, (H, W, 3) uint8 RGB) of every frame, in presentation order of decoding.
    A stream that breaks off mid-way is an :class:`InputError` naming the frame."""
    path = Path(path)
    av = _av()
    with _open(path) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        i = -1
        try:
            for i, fr in enumerate(c.decode(s)):
                t = float(fr.time) if fr.time is not None else (i / float(s.average_rate)
                                                                 if s.average_rate else float(i))
                yield i, t, fr.to_ndarray(format="rgb24")
        except av.error.FFmpegError as e:
            raise InputError(f"{path}: the video cannot be decoded after frame {i + 1} ({e})") from None
        if i < 0:
            raise InputError(f"{path}: the video holds no decodable frame")
