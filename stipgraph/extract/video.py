"""A video file and a sorted list of frame indices -> those frames, decoded in order, as RGB arrays."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stipgraph.errors import InputError

FFMPEG_LOG_LEVEL = "OPENCV_FFMPEG_LOGLEVEL"
"""OpenCV's setting of the FFmpeg log level, read once, when its FFmpeg backend first opens a file (so it is set
when this module is imported, before any clip is opened)."""
AV_LOG_QUIET = -8


def quiet_decoder() -> None:
    """Keep FFmpeg's own log ("moov atom not found", "header damaged") off stderr, so a bad clip gives our
    one error line alone; a level the user set, or OpenCV's FFmpeg debug switch, is left as it is."""
    if "OPENCV_FFMPEG_DEBUG" not in os.environ:
        os.environ.setdefault(FFMPEG_LOG_LEVEL, str(AV_LOG_QUIET))


quiet_decoder()


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video (the frame count is the container's claim)."""

    n_frames: int
    width: int
    height: int
    fps: float


def _open(path: Path) -> cv2.VideoCapture:
    if not path.exists():
        raise InputError("video file not found", path)
    if not path.is_file():
        raise InputError("not a file (a video file was expected)", path)
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise InputError("cannot open as a video (unreadable file or unsupported format)", path)
    return capture


def probe_video(path: str | Path) -> VideoInfo:
    """Frame count, size and frame rate as the container reports them (nothing is decoded)."""
    path = Path(path)
    capture = _open(path)
    try:
        return VideoInfo(
            n_frames=int(capture.get(cv2.CAP_PROP_FRAME_COUNT)),
            width=int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
            height=int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            fps=float(capture.get(cv2.CAP_PROP_FPS)),
        )
    finally:
        capture.release()


def _checked_frames(wanted_frames: Iterable[int]) -> list[int]:
    frames = [int(f) for f in wanted_frames]
    if frames and frames[0] < 0:
        raise ValueError(f"frame indices must be >= 0, got {frames[0]}")
    for before, after in zip(frames, frames[1:]):
        if after <= before:
            raise ValueError(f"wanted frames must be strictly increasing, got {before} then {after}")
    return frames


def iter_frames(
    path: str | Path,
    wanted_frames: Iterable[int],
    expected_size: tuple[int, int] | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield `(frame_index, rgb)` for each wanted frame, `rgb` uint8 `(H, W, 3)`.

    Decodes sequentially from the first frame (skipped frames are only grabbed, never seeked
    to), so frame indices are exact even where the container's seek index is not. Holds one
    frame at a time. `wanted_frames` must be strictly increasing (0-based). `expected_size` is
    `(width, height)`; a frame of another size is an input error, as is a video that ends before
    the last wanted frame.
    """
    path = Path(path)
    frames = _checked_frames(wanted_frames)
    if not frames:
        return
    capture = _open(path)
    try:
        position = 0  # index of the next frame the decoder will return
        for wanted in frames:
            while position < wanted:
                if not capture.grab():
                    raise _too_short(path, position, wanted)
                position += 1
            ok, bgr = capture.read()
            if not ok or bgr is None:
                if position == 0:
                    raise InputError("no decodable frame (not a video, or an empty one)", path)
                raise _too_short(path, position, wanted)
            position += 1
            if bgr.ndim != 3 or bgr.shape[2] != 3:
                raise InputError(f"frame {wanted} has shape {bgr.shape}, expected (H, W, 3)", path)
            if expected_size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(expected_size):
                raise InputError(
                    f"frame {wanted} is {bgr.shape[1]}x{bgr.shape[0]}, "
                    f"the annotations say {expected_size[0]}x{expected_size[1]}",
                    path,
                )
            yield wanted, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    finally:
        capture.release()


def _too_short(path: Path, position: int, wanted: int) -> InputError:
    if position == 0:
        return InputError("no decodable frame (not a video, or an empty one)", path)
    return InputError(
        f"video ends after frame {position - 1} (0-based), but the annotations need frame {wanted}", path
    )
