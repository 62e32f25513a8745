"""A clip FFmpeg cannot open (cut short before its index, or not a video) gives our one error line alone: the
decoder's own log ("moov atom not found") stays off stderr. FFmpeg writes to the process's stderr, so each
case runs the command line in a fresh process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

VIDEO = "video_0157"


def cut_clip(path: Path) -> Path:
    """A real mp4 cut in half: its index (the moov atom, written last) is gone."""
    whole = path.with_name("whole.mp4")
    writer = cv2.VideoWriter(str(whole), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48))
    for index in range(30):
        writer.write(np.full((48, 64, 3), index * 8, np.uint8))
    writer.release()
    data = whole.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    whole.unlink()
    return path


def fresh_environment() -> dict[str, str]:
    """This process's environment without the FFmpeg log settings that importing stipgraph may have set."""
    return {name: value for name, value in os.environ.items()
            if name not in ("OPENCV_FFMPEG_LOGLEVEL", "OPENCV_FFMPEG_DEBUG")} | {"STIPGRAPH_OFFLINE": "1"}


@pytest.mark.parametrize("clip", ["cut", "text"])
@pytest.mark.slow
def test_visual_features_of_a_bad_clip_print_one_line(make_jaad_root, tmp_path, clip):
    root = make_jaad_root(train=[VIDEO])
    path = root / "JAAD_clips" / f"{VIDEO}.mp4"
    path.parent.mkdir()
    if clip == "cut":
        cut_clip(path)
    else:
        path.write_text("this is not a video\n" * 50)
    command = [sys.executable, "-m", "stipgraph", "features", "--dataset", "jaad", "--root", str(root), "--out",
               str(tmp_path / "c.h5"), "--mode", "visual", "--encoder", "random", "--input-size", "32",
               "--no-progress"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=fresh_environment(),
                          cwd=Path(__file__).resolve().parents[1])
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2, done.stderr
    assert lines == [f"error: {path}: cannot open as a video (unreadable file or unsupported format)"], done.stderr
    assert not (tmp_path / "c.h5").exists()
