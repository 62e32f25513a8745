"""Frame-accurate sequential decoding of tiny synthetic mp4 files whose frames encode their index."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stipgraph.errors import InputError
from stipgraph.extract.video import iter_frames, probe_video

WIDTH, HEIGHT, CELL = 80, 48, 8  # a 10 x 6 grid of 8-pixel cells: up to 60 distinct frames
COLUMNS = WIDTH // CELL


def write_index_video(path: Path, n_frames: int, size: tuple[int, int] = (WIDTH, HEIGHT)) -> Path:
    """An mp4 whose frame i is black with a white cell at grid position i."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, size)
    assert writer.isOpened()
    for index in range(n_frames):
        frame = np.zeros((size[1], size[0], 3), np.uint8)
        row, column = divmod(index, COLUMNS)
        frame[row * CELL : (row + 1) * CELL, column * CELL : (column + 1) * CELL] = 255
        writer.write(frame)
    writer.release()
    return path


def decoded_index(rgb: np.ndarray) -> int:
    cells = rgb[..., 0].reshape(HEIGHT // CELL, CELL, COLUMNS, CELL).mean(axis=(1, 3))  # (6, 10)
    return int(np.argmax(cells))


@pytest.fixture(scope="module")
def index_video(tmp_path_factory) -> Path:
    return write_index_video(tmp_path_factory.mktemp("video") / "index.mp4", 40)


def test_sparse_frames_decode_to_their_index(index_video):
    wanted = [0, 1, 7, 8, 20, 33, 39]
    got = list(iter_frames(index_video, wanted, expected_size=(WIDTH, HEIGHT)))
    assert [f for f, _ in got] == wanted
    for frame_index, rgb in got:
        assert rgb.dtype == np.uint8 and rgb.shape == (HEIGHT, WIDTH, 3)
        assert decoded_index(rgb) == frame_index


def test_every_frame_and_rgb_order(tmp_path):
    path = tmp_path / "red.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (32, 32))
    for _ in range(3):
        writer.write(np.tile(np.array([0, 0, 255], np.uint8), (32, 32, 1)))  # red in BGR
    writer.release()
    frames = list(iter_frames(path, range(3)))
    assert len(frames) == 3
    mean = frames[0][1].reshape(-1, 3).mean(axis=0)
    assert mean[0] > 200 and mean[2] < 50  # red channel first


def test_probe(index_video):
    info = probe_video(index_video)
    assert (info.width, info.height) == (WIDTH, HEIGHT)
    assert info.n_frames == 40


def test_no_frames_wanted_opens_nothing(tmp_path):
    assert list(iter_frames(tmp_path / "absent.mp4", [])) == []


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found") as error:
        list(iter_frames(tmp_path / "absent.mp4", [0]))
    assert error.value.path == str(tmp_path / "absent.mp4")


def test_not_a_video(tmp_path):
    path = tmp_path / "text.mp4"
    path.write_text("this is not a video\n" * 50)
    with pytest.raises(InputError) as error:
        list(iter_frames(path, [0]))
    assert str(path) in str(error.value)


def test_video_shorter_than_annotations(index_video):
    with pytest.raises(InputError, match=r"ends after frame 39 .*need frame 45"):
        list(iter_frames(index_video, [3, 45]))


def test_unexpected_frame_size(index_video):
    with pytest.raises(InputError, match="80x48, the annotations say 1920x1080"):
        list(iter_frames(index_video, [0], expected_size=(1920, 1080)))


def test_unsorted_frames_rejected(index_video):
    with pytest.raises(ValueError):
        list(iter_frames(index_video, [5, 2]))
